"""``python -m mpf_ros soak --minutes M``: the localizer node for M minutes under a camera,
with its lifecycle cycled and its map swapped, measured per minute.

A thread streams a bag in a loop at ``--hz`` (each frame restamped with the wall clock, like a
live camera that never stops) to the installed localizer node, in its own process. Every
``--cycle-seconds`` the main thread either deactivates and re-activates the node or, every
other time, deactivates, cleans up, points ``map_path`` at the other of two maps and
configures and activates again. The two maps have different template names (``A/...`` and
``B/...``) and sizes, so that every /mpf/match says which map answered it.

Reported per minute: frames sent, frames that reached the node ("in" = processed + dropped
+ rejected, from the node's deactivate log lines; the rest were sent while it was inactive),
answered (/mpf/match arrivals, which must equal processed), dropped / rejected / lost, latency from the
image stamp to the arrival of its match (p50/p95/p99), the node's RSS. At the end: RSS at start
and end, every transition's duration, and the map check: a match to a frame sent after a map
swap completed that names the old map, or a template index outside its map, is a violation.

Defaults need no dataset: the built-in demo route gives the bag and both maps; ``--bag``,
``--map`` and ``--map2`` run it on your own.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

log = logging.getLogger('mpf_ros')

_DEACTIVATED = re.compile(r'deactivated after (\d+) frames \((\d+) dropped, (\d+) rejected, '
                          r'(?:(\d+) lost|lost: not reported by the rmw)(?:, (\d+) FAILED)?\)')


def _rss_mb(pid: int) -> float:
    try:
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float('nan')


def demo_inputs(work: Path, methods: tuple[str, ...]) -> tuple[Path, Path, Path, str]:
    """Two maps of the demo route (A: places 0-159, B: places 40-239, names prefixed A/ and
    B/) and a bag of its query traverse. Returns ``(map_a, map_b, bag, topic)``."""
    import cv2
    from mpf_ros.bags import make_bag
    from mpf_ros.core.config import ExtractorConfig
    from mpf_ros.core.eval.demo_route import make_demo_route
    from mpf_ros.core.describe.extractor import FeatureExtractor
    from mpf_ros.core.map.build import build_store
    route = make_demo_route(240)
    ex = FeatureExtractor(dataclasses.replace(ExtractorConfig(), methods=methods))
    for label, lo, hi in (('A', 0, 160), ('B', 40, 240)):
        store = build_store(route.reference[lo:hi], ex, [f'{label}/ref{i:03d}'
                                                         for i in range(lo, hi)],
                            source=f'demo route places {lo}-{hi - 1}')
        store.save(work / f'map_{label}.npz')
    (work / 'query').mkdir(exist_ok=True)
    for i, f in enumerate(route.query):
        cv2.imwrite(str(work / 'query' / f'{i:04d}.png'), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    topic = '/mpf_soak/image'
    make_bag(work / 'query', work / 'query_bag', topic=topic, rate=20.0)
    return work / 'map_A.npz', work / 'map_B.npz', work / 'query_bag', topic


class _Streamer(threading.Thread):
    """Publishes the bag's images in a loop at ``hz``, restamped; records each send."""

    def __init__(self, node, bag: Path, topic: str, hz: float) -> None:
        super().__init__(name='mpf_soak_stream', daemon=True)
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CompressedImage, Image
        from rosbags.rosbag2 import Reader
        from mpf_ros.bags import image_connections
        self.node, self.bag, self.hz = node, bag, hz
        with Reader(bag) as reader:
            conns = image_connections(reader, topic)
            self.topic = conns[0].topic
            self.msg_type = Image if conns[0].msgtype.endswith('/Image') else CompressedImage
        self.pub = node.create_publisher(self.msg_type, self.topic,
                                         QoSProfile(depth=10,
                                                    reliability=ReliabilityPolicy.RELIABLE))
        self.sent: dict[int, tuple[float, int, bool]] = {}  # stamp ns -> (t, epoch, active)
        self.epoch, self.active = 0, False
        self.loops = 0
        self._halt = threading.Event()

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        from rclpy.serialization import deserialize_message, serialize_message
        from rosbags.rosbag2 import Reader
        from mpf_ros.bags import image_connections
        count, t0 = 0, time.monotonic()
        while not self._halt.is_set():
            with Reader(self.bag) as reader:  # one message at a time, never the whole bag
                conns = image_connections(reader, self.topic)
                for _, _, raw in reader.messages(connections=conns):
                    if self._halt.is_set():
                        return
                    delay = t0 + count / self.hz - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    msg = deserialize_message(bytes(raw), self.msg_type)
                    now = self.node.get_clock().now()
                    msg.header.stamp = now.to_msg()
                    self.sent[now.nanoseconds] = (time.monotonic(), self.epoch, self.active)
                    self.pub.publish(serialize_message(msg))
                    count += 1
            self.loops += 1


def _percentiles(values) -> dict:
    a = np.asarray(values, float)
    if not a.size:
        return {'p50': None, 'p95': None, 'p99': None}
    return {f'p{q}': round(float(np.percentile(a, q)), 1) for q in (50, 95, 99)}


def soak(minutes: float, hz: float = 20.0, cycle_seconds: float = 5.0,
         methods: tuple[str, ...] = ('sad', 'hog', 'cnn', 'cnnd'), preset: str = 'robust',
         bag: Path | None = None, topic: str | None = None, map_a: Path | None = None,
         map_b: Path | None = None, progress=print, pipeline: bool = False) -> dict:
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    from mpf_ros_msgs.msg import Match

    from mpf_ros.core.map.store import header_of
    from mpf_ros.ros.client import LifecycleClient
    from mpf_ros.ros.launch import spinning_node, start_localizer, stop_localizer
    from mpf_ros.ros.play import wait_for_subscribers

    tmp = tempfile.TemporaryDirectory(prefix='mpf_soak_')
    work = Path(tmp.name)
    if bag is None:
        map_a, map_b, bag, topic = demo_inputs(work, methods)
    maps = {'A': Path(map_a), 'B': Path(map_b)}
    sizes = {k: int(header_of(p)['n_templates']) for k, p in maps.items()}
    names = {k: set(header_of(p)['names']) for k, p in maps.items()}
    if names['A'] & names['B']:
        log.warning('the two maps share %d template names: a match to a shared name cannot be '
                    'told apart by name (only its index range is checked); build them with '
                    'distinct names for the full check', len(names['A'] & names['B']))

    from rosbags.rosbag2 import Reader
    from mpf_ros.bags import image_connections
    with Reader(Path(bag)) as reader:  # the bag's image topic (refused clearly if ambiguous)
        topic = image_connections(reader, topic)[0].topic
    proc = start_localizer({'map_path': maps['A'], 'image_topic': topic,
                            'preset': preset, 'queue_size': 2,
                            'pipeline': bool(pipeline)},
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, '')),
                              daemon=True)
    reader.start()
    matches: list[tuple[float, int, str, int, bool]] = []
    transitions: list[dict] = []
    violations: list[str] = []
    minutes_out: list[dict] = []
    current = 'A'
    epoch_map: dict[int, str] = {}
    try:
        with spinning_node('mpf_soak') as node:
            def on_match(m) -> None:
                stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                matches.append((time.monotonic(), stamp, m.template_name,
                                int(m.template_index), bool(m.localized)))
            node.create_subscription(Match, '/mpf/match', on_match, 100)
            client = LifecycleClient(node)
            if not client.wait(60):
                raise TimeoutError('the localizer node did not come up within 60 s')
            streamer = _Streamer(node, Path(bag), topic, hz)

            def transition(name: str) -> bool:
                t0 = time.monotonic()
                ok = client.change(name)
                transitions.append({'transition': name, 'ok': ok, 'map': current,
                                    'seconds': round(time.monotonic() - t0, 3)})
                if not ok:
                    violations.append(f'{name} failed (map {current})')
                return ok

            def activate() -> None:
                streamer.epoch += 1
                epoch_map[streamer.epoch] = current
                transition('activate')
                # frames count as "in" once the node's new subscription has matched (what a
                # camera sends before that never reaches it, and is not counted as lost)
                wait_for_subscribers(streamer.pub, 1, 10.0, 0.3)
                streamer.active = True

            transition('configure')
            activate()
            if streamer.pub.get_subscription_count() < 1:
                raise TimeoutError('the node did not subscribe within 10 s')
            rss_start = _rss_mb(proc.pid)
            streamer.start()
            t_start = time.monotonic()
            t_end = t_start + minutes * 60.0
            next_cycle = t_start + cycle_seconds
            next_minute = t_start + 60.0
            minute_start, match_mark, line_mark = t_start, 0, 0
            cycles = 0

            def close_minute(now: float) -> None:
                nonlocal minute_start, match_mark, line_mark
                sent = [v for v in streamer.sent.values() if minute_start <= v[0] < now]
                got = matches[match_mark:]
                lat = [(t - streamer.sent[s][0]) * 1000.0 for t, s, *_ in got
                       if s in streamer.sent]
                counts = np.zeros(5, int)  # processed, dropped, rejected, lost, failed
                for line in lines[line_mark:]:
                    m = _DEACTIVATED.search(line)
                    if m:
                        counts += [int(m.group(k) or 0) for k in range(1, 6)]
                processed, dropped, rejected, lost, failed = (int(c) for c in counts)
                row = {'minute': len(minutes_out) + 1,
                       'seconds': round(now - minute_start, 1), 'sent': len(sent),
                       'in': processed + dropped + rejected, 'processed': processed,
                       'answered': len(got), 'dropped': dropped, 'rejected': rejected,
                       'lost': lost, 'failed': failed, 'latency_ms': _percentiles(lat),
                       'rss_mb': round(_rss_mb(proc.pid), 1)}
                minutes_out.append(row)
                progress(f'minute {row["minute"]}: in {row["in"]} answered {row["answered"]} '
                         f'dropped {row["dropped"]} rejected {row["rejected"]} lost '
                         f'{row["lost"]} latency p50/p95/p99 {row["latency_ms"]["p50"]}/'
                         f'{row["latency_ms"]["p95"]}/{row["latency_ms"]["p99"]} ms, RSS '
                         f'{row["rss_mb"]} MB')
                minute_start, match_mark, line_mark = now, len(matches), len(lines)

            while True:
                now = time.monotonic()
                if proc.poll() is not None:
                    violations.append(f'the node exited with code {proc.returncode}')
                    break
                if now >= t_end:
                    break
                if now >= next_minute:
                    close_minute(now)
                    next_minute += 60.0
                if now >= next_cycle:
                    cycles += 1
                    streamer.active = False
                    transition('deactivate')
                    if cycles % 2 == 0:  # swap the map
                        transition('cleanup')
                        current = 'B' if current == 'A' else 'A'
                        ok, reason = client.set_parameter('map_path', str(maps[current]))
                        if not ok:
                            violations.append(f'map_path refused: {reason}')
                        transition('configure')
                    activate()
                    next_cycle = time.monotonic() + cycle_seconds
                time.sleep(0.05)
            streamer.active = False
            transition('deactivate')
            streamer.stop()
            streamer.join(5.0)
            time.sleep(2.0)  # the last matches still on their way
            close_minute(time.monotonic())
            rss_end = _rss_mb(proc.pid)
            transition('cleanup')
            client.close()
    finally:
        alive = proc.poll() is None
        stop_localizer(proc)
        reader.join(5.0)
        tmp.cleanup()

    violations += check_maps(matches, streamer.sent, epoch_map, names, sizes)
    if not alive:
        violations.append('the node was not alive at the end')
    total = {k: sum(r[k] for r in minutes_out) for k in ('sent', 'in', 'processed', 'answered',
                                                         'dropped', 'rejected', 'lost',
                                                         'failed')}
    # every frame the node processed published one /mpf/match; each must have arrived here
    if total['answered'] != total['processed']:
        violations.append(f'{total["processed"]} frames processed by the node but '
                          f'{total["answered"]} matches arrived')
    if total['failed']:
        violations.append(f'{total["failed"]} frames failed with internal errors')
    # per activation: the node's processed count (its k-th deactivate line) against the
    # matches that arrived for frames sent in that activation
    per_epoch = [int(m.group(1)) for m in (_DEACTIVATED.search(x) for x in lines) if m]
    arrived = np.zeros(len(epoch_map) + 2, int)
    for _, stamp, *_ in matches:
        if stamp in streamer.sent:
            arrived[streamer.sent[stamp][1]] += 1
    short = [{'activation': k + 1, 'processed': p, 'arrived': int(arrived[k + 1])}
             for k, p in enumerate(per_epoch) if k + 1 < len(arrived) and arrived[k + 1] != p]
    lat_all = [(t - streamer.sent[s][0]) * 1000.0 for t, s, *_ in matches if s in streamer.sent]
    tr = {}
    for t in transitions:
        tr.setdefault(t['transition'], []).append(t['seconds'])
    return {
        'minutes': minutes, 'hz': hz, 'cycle_seconds': cycle_seconds, 'methods': list(methods),
        'preset': preset, 'bag_loops': streamer.loops, 'lifecycle_cycles': cycles,
        'map_swaps': cycles // 2, 'per_minute': minutes_out, 'total': total,
        'latency_ms': _percentiles(lat_all), 'rss_mb_start': round(rss_start, 1),
        'rss_mb_end': round(rss_end, 1),
        'transitions': {k: {'count': len(v), 'max_s': max(v), 'median_s': float(np.median(v))}
                        for k, v in tr.items()},
        'matches_checked': len(matches), 'node_alive_at_end': alive, 'violations': violations,
        'activations_with_missing_matches': short,
    }


def check_maps(matches, sent: dict, epoch_map: dict, names: dict, sizes: dict) -> list[str]:
    """The map check of a soak. ``matches``: ``(arrival, stamp_ns, template_name, index,
    localized)``; ``sent``: stamp -> ``(time, epoch, active)``; ``epoch_map``: epoch -> map
    label; ``names``/``sizes``: label -> template names / count. A match to a frame sent while
    the node was active in an epoch must name a template of that epoch's map, with an index
    inside it; a match to a frame never sent is a violation too. Returns the violations."""
    wrong_map = out_of_range = unknown = 0
    for _, stamp, name, index, localized in matches:
        if stamp not in sent:
            unknown += 1
            continue
        _, epoch, active = sent[stamp]
        if not localized:
            continue
        expected = epoch_map.get(epoch)
        owners = [k for k in names if name in names[k]]  # both, when the maps share names
        if active and expected is not None and owners and expected not in owners:
            wrong_map += 1
        owner = expected if expected in owners else (owners[0] if owners else None)
        if owner is None or not 0 <= index < sizes[owner]:
            out_of_range += 1
    out = []
    if wrong_map:
        out.append(f'{wrong_map} matches named another map than the one configured when '
                   'their frame was sent')
    if out_of_range:
        out.append(f'{out_of_range} matches with a template unknown or outside their map')
    if unknown:
        out.append(f'{unknown} matches to frames this soak never sent')
    return out


def add_arguments(p) -> None:
    p.add_argument('--minutes', type=float, default=10.0, help='duration (default 10)')
    p.add_argument('--hz', type=float, default=20.0, help='camera rate (default 20)')
    p.add_argument('--cycle-seconds', type=float, default=5.0,
                   help='seconds between lifecycle cycles; every other cycle swaps the map '
                   '(default 5)')
    p.add_argument('--methods', default='sad,hog,cnn,cnnd')
    p.add_argument('--preset', default='robust')
    p.add_argument('--bag', type=Path, help='bag to stream (default: the demo route)')
    p.add_argument('--topic', help='image topic in --bag')
    p.add_argument('--map', type=Path, help='first map (with --bag)')
    p.add_argument('--map2', type=Path, help='second map, swapped in every other cycle')
    p.add_argument('--json', type=Path, help='write the report here')
    p.add_argument('--pipeline', action='store_true',
                   help="the node's pipeline parameter (extraction and matching as two stages)")


def main(args) -> int:
    from mpf_ros.core.config import ALL_METHODS
    from mpf_ros.core.errors import ConfigError
    if not args.minutes > 0:
        raise ConfigError(f'--minutes: expected > 0, got {args.minutes}')
    if not 0 < args.hz <= 200:
        raise ConfigError(f'--hz: expected 0 < hz <= 200, got {args.hz}')
    if not args.cycle_seconds >= 1:
        raise ConfigError(f'--cycle-seconds: expected >= 1, got {args.cycle_seconds}')
    methods = tuple(m.strip() for m in args.methods.split(',') if m.strip())
    if not methods or any(m not in ALL_METHODS for m in methods):
        raise ConfigError(f'--methods: expected a subset of {",".join(ALL_METHODS)}, got '
                          f'{args.methods!r}')
    own = [args.bag, args.map, args.map2]
    if any(x is not None for x in own) and not all(x is not None for x in own):
        raise ConfigError('--bag, --map and --map2 go together (or none: the demo route)')
    report = soak(args.minutes, args.hz, args.cycle_seconds, methods, args.preset, args.bag,
                  args.topic, args.map, args.map2, pipeline=args.pipeline)
    t = report['total']
    print(f'summary: {report["minutes"]} min at {report["hz"]} Hz, {report["lifecycle_cycles"]} '
          f'lifecycle cycles ({report["map_swaps"]} map swaps), frames in {t["in"]} answered '
          f'{t["answered"]} dropped {t["dropped"]} rejected {t["rejected"]} lost {t["lost"]} '
          f'(of {t["sent"]} sent; the rest while the node was inactive), '
          f'latency p50/p95/p99 {report["latency_ms"]["p50"]}/{report["latency_ms"]["p95"]}/'
          f'{report["latency_ms"]["p99"]} ms, RSS {report["rss_mb_start"]} -> '
          f'{report["rss_mb_end"]} MB, {report["matches_checked"]} matches checked against '
          f'their map, violations: {report["violations"] or "none"}')
    for name, tr in report['transitions'].items():
        print(f'  {name:10s} x{tr["count"]}: median {tr["median_s"]:.2f} s, max {tr["max_s"]:.2f} s')
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 1 if report['violations'] else 0

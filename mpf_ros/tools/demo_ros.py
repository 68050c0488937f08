"""The demo through ROS 2: map -> bag -> localizer node (own process) -> replay -> summary.

Builds the map from the reference traverse, converts the query traverse to a rosbag2, starts
the installed ``localizer`` executable, configures and activates it through its lifecycle
services, replays the bag into it, prints a live line per second from /mpf/match and a final
summary against the ground truth.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mpf_ros.core.errors import ConfigError
from mpf_ros.core.config import ExtractorConfig, engine_config_from_preset
from mpf_ros.core.describe.extractor import FeatureExtractor
from mpf_ros.core.map.build import build_store

log = logging.getLogger('mpf_ros')


def main(args) -> int:
    from mpf_ros.core.eval.metrics import precision_text
    from mpf_ros.tools.demo import frames_from_args, score_run
    from mpf_ros.tools.evaluate import pr_score, ranking
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    from mpf_ros_msgs.msg import Match

    from mpf_ros.bags import make_bag
    from mpf_ros.ros.client import LifecycleClient
    from mpf_ros.ros.launch import spinning_node, start_localizer, stop_localizer
    from mpf_ros.ros.play import play

    cfg = engine_config_from_preset(args.preset, methods=args.methods, fusion=args.fusion)
    if cfg.fusion != engine_config_from_preset(args.preset).fusion:
        raise ConfigError(f'--fusion {args.fusion} with --ros: the node runs the preset\'s '
                          f'fusion ({engine_config_from_preset(args.preset).fusion}); leave '
                          f'--fusion out, or run the demo without --ros')
    work = Path(tempfile.mkdtemp(prefix='mpf_demo_'))
    t0 = time.perf_counter()
    ref_frames, q_frames, gt, names, label = frames_from_args(args)
    extractor = FeatureExtractor(ExtractorConfig(methods=cfg.methods))
    store = build_store(ref_frames, extractor, names, source=label)
    map_path = Path(args.map) if args.map else work / 'map.npz'
    store.save(map_path)
    log.info('map: %d templates (%s) -> %s in %.1f s', store.n_templates,
             ','.join(store.methods), map_path, time.perf_counter() - t0)
    (work / 'query').mkdir()
    for i, f in enumerate(q_frames):
        cv2.imwrite(str(work / 'query' / f'{i:05d}.png'), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    n_query = len(q_frames)
    bag = work / 'query_bag'
    make_bag(work / 'query', bag, topic='/demo/image', rate=args.hz)

    # a replay wants every frame answered: the writer keeps every image until the node has
    # it (play's guarantee) and the node's reader holds 5 s of frames at 20 Hz, so that a
    # moment in which its executor does not run (a loaded machine) loses nothing; a camera
    # driver at the default (queue_size 2) would rather drop stale frames
    params = {'map_path': map_path, 'image_topic': '/demo/image', 'preset': args.preset,
              'queue_size': 100}
    node_proc = start_localizer(params)
    received: list = []
    arrival: list[float] = []
    last = [time.monotonic()]
    with spinning_node('mpf_demo') as node:
        def on_match(msg) -> None:
            now = node.get_clock().now().nanoseconds * 1e-9
            received.append(msg)
            arrival.append((now - (msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9))
                           * 1e3)
            if time.monotonic() - last[0] >= 1.0:
                last[0] = time.monotonic()
                i = len(received) - 1
                ok = 'correct' if gt.correct(i, msg.template_index) else 'wrong'
                print(f'frame {msg.frame_index:4d}: template {msg.template_index:4d} ({ok}) '
                      f'quality {msg.quality:.3f} confidence {msg.confidence:.3f} '
                      f'{"accepted" if msg.accepted else "rejected"}  seq '
                      f'{msg.sequence_length:2d}  latency {arrival[-1]:.0f} ms', flush=True)

        node.create_subscription(Match, '/mpf/match', on_match, 100)
        client = LifecycleClient(node)
        try:
            if not client.wait(60):
                raise RuntimeError('the localizer node did not come up')
            if not client.change('configure'):
                raise RuntimeError('configure failed (see the node log above)')
            client.change('activate')
            play(bag, hz=args.hz, wait_subscribers=1, node=node, restamp=True, guarantee=True)
            deadline = time.monotonic() + 30
            while len(received) < n_query and time.monotonic() < deadline:
                time.sleep(0.05)
            client.change('deactivate')
        finally:
            stop_localizer(node_proc, 10.0)
    s, n_accepted, precision, recall = score_run(
        [m.template_index for m in received],
        ranking(pr_score(cfg), [m.localized for m in received], [m.quality for m in received],
                [m.confidence for m in received]),
        [m.accepted for m in received], gt)
    lat = np.array(arrival) if arrival else np.array([np.nan])
    print(f'summary: {len(received)}/{n_query} frames answered by the node, {n_accepted} '
          f'accepted matches, precision {precision_text(precision, n_accepted)}, '
          f'recall {recall:.3f} at '
          f'{cfg.acceptance_rule()}; R@1 {s["recall_at_1"]:.3f}, AUC {s["auc"]:.3f}, '
          f'R@100%P {s["recall_at_100p"]:.3f}; stamp-to-match latency median '
          f'{np.median(lat):.1f} ms, p95 {np.percentile(lat, 95):.1f} ms at {args.hz:g} Hz')
    if args.json:
        import json
        Path(args.json).write_text(json.dumps({
            'frames': n_query, 'answered': len(received), 'accepted': n_accepted,
            'precision': precision, 'recall': recall, 'recall_at_1': s['recall_at_1'],
            'auc': s['auc'], 'recall_at_100p': s['recall_at_100p'],
            'latency_ms_median': float(np.median(lat)),
            'latency_ms_p95': float(np.percentile(lat, 95))}, indent=1))
    return 0 if len(received) == n_query else 1

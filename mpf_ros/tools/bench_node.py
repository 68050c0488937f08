"""``python -m mpf_ros bench-node``: the localizer node under a camera-like load.

Starts the installed ``localizer`` in its own process with an N-template map (synthetic
descriptors with the real network identity), publishes 640x480 rgb8 images at ``--hz`` from
this process, each stamped when sent, and reports the latency from image stamp to the
/mpf/match that answers it (median, p95), the throughput and what the node's diagnostics say
about dropped frames, and the node process's memory: its RSS once the map is loaded and its
peak RSS (``VmHWM`` of the node's own process, read before it is stopped).

``--map PATH`` runs it on a map you have (one ``build-map`` wrote, or the synthetic ones
``bench --workdir`` leaves); otherwise an N-template synthetic map is written in its stored
form, as ``bench`` writes one (``--map-codec``, compact by default), so N = 100 000 needs no
float copy of the map in this process.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mpf_ros.core.config import ExtractorConfig
from mpf_ros.core.eval.demo_route import make_demo_route
from mpf_ros.core.describe.extractor import FeatureExtractor
from mpf_ros.core.map.store import TemplateStore
from mpf_ros.tools.bench import write_synthetic_map


def _status_mb(pid: int, key: str) -> float:
    """``key`` (VmRSS, VmHWM) of process ``pid`` in MB, NaN once it is gone."""
    try:
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith(key + ':'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float('nan')


def main(args) -> int:
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if args.dds_profile:
        from mpf_ros.ros.launch import shipped_dds_profile
        profile = shipped_dds_profile() if args.dds_profile == 'shipped' else \
            Path(args.dds_profile)
        if not profile.is_file():
            raise FileNotFoundError(f'--dds-profile: no such file {profile}')
        # read by Fast DDS when this process and the node create their participants
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)
        print(f'DDS profile: {profile}')
    if args.n < 1:
        raise ValueError(f'--n: expected a map size >= 1, got {args.n}')
    work = None
    if args.map is not None:
        map_path = Path(args.map)
        if not map_path.exists():
            raise FileNotFoundError(f'--map: no such map {map_path}')
        n = TemplateStore.load(map_path).n_templates
    else:
        work = Path(tempfile.mkdtemp(prefix='mpf_bench_node_'))
        ex = FeatureExtractor(ExtractorConfig())
        map_path = work / 'map'
        write_synthetic_map(map_path, args.n, ex.config, ex, args.map_codec,
                            np.random.default_rng(0))
        n = args.n
        del ex
    try:
        return _measure(args, map_path, n)
    finally:
        if work is not None:  # the synthetic map (711 MB at N = 100 000) is not left behind
            shutil.rmtree(work, ignore_errors=True)


def _measure(args, map_path: Path, n: int) -> int:
    """Start the node on ``map_path`` (``n`` templates), stream the frames, report."""
    from diagnostic_msgs.msg import DiagnosticArray
    from mpf_ros_msgs.msg import Match
    from sensor_msgs.msg import Image

    from mpf_ros.ros.client import LifecycleClient
    from mpf_ros.ros.launch import spinning_node, start_localizer, stop_localizer
    from mpf_ros.ros.play import wait_for_subscribers

    frames = [cv2.resize(f, (640, 480), interpolation=cv2.INTER_LINEAR)
              for f in make_demo_route(80).query[:60]]

    params = {'map_path': map_path, 'image_topic': '/bench/image',
              'queue_size': args.queue_size}
    if args.search:
        params['search'] = args.search
    if args.pipeline:
        params['pipeline'] = True
    if args.cnn_backend:
        params['cnn_backend'] = args.cnn_backend
    t_start = time.monotonic()
    proc = start_localizer(params, stdout=subprocess.DEVNULL)
    rss_loaded = peak = float("nan")
    torch_loaded, t_up, t_active = None, t_start, t_start
    lat, diags = [], []
    with spinning_node('mpf_bench_node') as node:
        def on_match(m) -> None:
            now = node.get_clock().now().nanoseconds * 1e-9
            lat.append((now - (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)) * 1e3)

        node.create_subscription(Match, '/mpf/match', on_match, 100)
        node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
        pub = node.create_publisher(Image, '/bench/image', 10)
        client = LifecycleClient(node)
        try:
            if not client.wait(60):
                raise RuntimeError('the localizer did not come up')
            t_up = time.monotonic()
            if not (client.change('configure') and client.change('activate')):
                raise RuntimeError('could not configure/activate the localizer')
            t_active = time.monotonic()
            rss_loaded = _status_mb(proc.pid, 'VmRSS')
            torch_loaded = _maps_torch(proc.pid)
            wait_for_subscribers(pub, 1, timeout=30.0, settle=1.0)
            msg = Image(height=480, width=640, encoding='rgb8', step=640 * 3)
            msg.header.frame_id = 'camera'
            payloads = [f.tobytes() for f in frames]
            t0 = time.monotonic()
            for i in range(args.frames):
                due = t0 + i / args.hz
                time.sleep(max(0.0, due - time.monotonic()))
                msg.data = payloads[i % len(payloads)]
                msg.header.stamp = node.get_clock().now().to_msg()
                pub.publish(msg)
            sent_s = time.monotonic() - t0
            time.sleep(2.5)
            client.change('deactivate')
            peak = _status_mb(proc.pid, 'VmHWM')
        finally:
            stop_localizer(proc, 15.0)
    stats = {kv.key: kv.value for d in diags for s in d.status for kv in s.values}
    a = np.array(lat) if lat else np.array([np.nan])
    out = {'n_templates': n, 'hz': args.hz, 'frames_sent': args.frames,
           'frames_answered': len(lat), 'send_duration_s': sent_s,
           'latency_ms_median': float(np.median(a)), 'latency_ms_p95': float(np.percentile(a, 95)),
           'throughput_hz': len(lat) / max(sent_s, 1e-9),
           'frames_dropped': int(stats.get('frames_dropped', -1)),
           # frames the node never saw (a KEEP_LAST reader overwritten), by the stamps
           'frames_missing_by_stamp': int(stats.get('frames_missing_by_stamp', -1)),
           'queue_size': args.queue_size,
           'dds_profile': os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE', ''),
           'search': args.search or 'auto (the node default)',
           'map': str(args.map) if args.map is not None else f'synthetic, {args.map_codec}',
           'node_rss_mb_loaded': rss_loaded, 'node_peak_rss_mb': peak,
           'startup_s': t_up - t_start, 'configure_activate_s': t_active - t_up,
           'cnn_backend': args.cnn_backend or 'auto (the node default)',
           'torch_loaded': torch_loaded, 'pipeline': bool(args.pipeline)}
    print(f'{args.frames} frames 640x480 rgb8 at {args.hz:g} Hz, map N={n}: '
          f'{len(lat)} answered ({out["frames_dropped"]} dropped by design, queue '
          f'{args.queue_size}; {out["frames_missing_by_stamp"]} missing by the stamps); '
          f'stamp -> /mpf/match latency median {out["latency_ms_median"]:.1f}'
          f' ms, p95 {out["latency_ms_p95"]:.1f} ms; throughput {out["throughput_hz"]:.1f} Hz; '
          f'node RSS {rss_loaded:.0f} MB with the map loaded, peak {peak:.0f} MB; up in '
          f'{out["startup_s"]:.1f} s, configured and active {out["configure_activate_s"]:.1f} s '
          f'later; torch {"loaded" if torch_loaded else "not loaded"}')
    if args.json:
        from mpf_ros.tools.provenance import provenance
        out.update(provenance('python -m mpf_ros ' + ' '.join(sys.argv[1:])))
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0



def _maps_torch(pid: int) -> bool | None:
    """Whether process ``pid`` has torch's library mapped (None when it cannot be read)."""
    try:
        with open(f'/proc/{pid}/maps') as f:
            return any('libtorch' in line for line in f)
    except OSError:
        return None


def add_arguments(p) -> None:
    p.add_argument('--n', type=int, default=1000, help='map size (a synthetic map)')
    p.add_argument('--map', type=Path, help='an existing map to run on instead (--n is ignored)')
    p.add_argument('--map-codec', choices=['compact', 'lossless'], default='compact',
                   help='how the synthetic map is stored (build-map --codec; default compact)')
    p.add_argument('--pipeline', action='store_true',
                   help="the node's pipeline parameter: extraction and matching as two stages")
    p.add_argument('--search', choices=['exact', 'fast', 'auto'],
                   help="the node's search parameter (default: the node's own, auto)")
    p.add_argument('--hz', type=float, default=20.0)
    p.add_argument('--frames', type=int, default=400)
    p.add_argument('--queue-size', type=int, default=2)
    p.add_argument('--cnn-backend', choices=['auto', 'torch', 'onnxruntime', 'openvino'],
                   help="the node's cnn_backend (default: the node's, auto)")
    p.add_argument('--dds-profile', help="Fast DDS XML profile for the node and this process: "
                   "'shipped' (config/fastdds_localhost.xml) or a path; default: Fast DDS's own "
                   "defaults (or FASTRTPS_DEFAULT_PROFILES_FILE if set)")
    p.add_argument('--json', type=Path)

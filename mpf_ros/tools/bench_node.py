"""``python -m mpf_ros bench-node``: the localizer node under a camera-like load.

Starts the installed ``localizer`` in its own process with an N-template map (synthetic
descriptors with the real network identity), publishes 640x480 rgb8 images at ``--hz`` from
this process, each stamped when sent, and reports the latency from image stamp to the
/mpf/match that answers it (median, p95), the throughput and what the node's diagnostics say
about dropped frames.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mpf_ros.core.config import ExtractorConfig
from mpf_ros.core.demo_route import make_demo_route
from mpf_ros.core.extractor import FeatureExtractor
from mpf_ros.core.store import TemplateStore
from mpf_ros.tools.bench import synthetic_descriptors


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
    from diagnostic_msgs.msg import DiagnosticArray
    from mpf_ros_msgs.msg import Match
    from sensor_msgs.msg import Image

    from mpf_ros.ros.client import LifecycleClient
    from mpf_ros.ros.launch import spinning_node, start_localizer, stop_localizer
    from mpf_ros.ros.play import wait_for_subscribers

    work = Path(tempfile.mkdtemp(prefix='mpf_bench_node_'))
    ex = FeatureExtractor(ExtractorConfig())
    rng = np.random.default_rng(0)
    desc = synthetic_descriptors(args.n, ex.backbone.channels, ex.backbone.grid, rng)
    store = TemplateStore(extractor=ex.config, network=ex.network_identity(), descriptors=desc,
                          names=[f't{i}' for i in range(args.n)], timestamps=np.full(args.n,
                                                                                     np.nan))
    store.save(work / 'map.npz')
    del ex
    frames = [cv2.resize(f, (640, 480), interpolation=cv2.INTER_LINEAR)
              for f in make_demo_route(80).query[:60]]

    proc = start_localizer({'map_path': work / 'map.npz', 'image_topic': '/bench/image',
                            'queue_size': args.queue_size}, stdout=subprocess.DEVNULL)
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
            if not (client.wait(60) and client.change('configure') and
                    client.change('activate')):
                raise RuntimeError('could not configure/activate the localizer')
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
        finally:
            stop_localizer(proc, 15.0)
    stats = {kv.key: kv.value for d in diags for s in d.status for kv in s.values}
    a = np.array(lat) if lat else np.array([np.nan])
    out = {'n_templates': args.n, 'hz': args.hz, 'frames_sent': args.frames,
           'frames_answered': len(lat), 'send_duration_s': sent_s,
           'latency_ms_median': float(np.median(a)), 'latency_ms_p95': float(np.percentile(a, 95)),
           'throughput_hz': len(lat) / max(sent_s, 1e-9),
           'frames_dropped': int(stats.get('frames_dropped', -1)),
           'queue_size': args.queue_size,
           'dds_profile': os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE', '')}
    print(f'{args.frames} frames 640x480 rgb8 at {args.hz:g} Hz, map N={args.n}: '
          f'{len(lat)} answered ({out["frames_dropped"]} dropped by design, queue '
          f'{args.queue_size}); stamp -> /mpf/match latency median {out["latency_ms_median"]:.1f}'
          f' ms, p95 {out["latency_ms_p95"]:.1f} ms; throughput {out["throughput_hz"]:.1f} Hz')
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


def add_arguments(p) -> None:
    p.add_argument('--n', type=int, default=1000, help='map size')
    p.add_argument('--hz', type=float, default=20.0)
    p.add_argument('--frames', type=int, default=400)
    p.add_argument('--queue-size', type=int, default=2)
    p.add_argument('--dds-profile', help="Fast DDS XML profile for the node and this process: "
                   "'shipped' (config/fastdds_localhost.xml) or a path; default: Fast DDS's own "
                   "defaults (or FASTRTPS_DEFAULT_PROFILES_FILE if set)")
    p.add_argument('--json', type=Path)

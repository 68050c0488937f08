"""Command line: ``python -m mpf_ros {build-map,evaluate,bench,demo,...}``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from mpf_ros.core.errors import MPFError


def _build_map(args) -> int:
    from mpf_ros.tools.traverse import build_from_source, extractor_config
    import dataclasses
    from mpf_ros.core.describe.cells import MAP_DIMS
    ecfg = extractor_config(args.methods, layer=args.layer, device=args.device,
                            resize=args.resize, crop_bottom=args.crop_bottom,
                            runtime=args.cnn_backend)
    if args.no_verification:
        ecfg = dataclasses.replace(ecfg, verify_block=-1)
    from mpf_ros.core.map.build import concatenate
    sources = [Path(p) for p in args.source]
    if args.metadata is not None and len(sources) > 1:
        raise MPFError('--metadata describes one image folder; a map of several traverses '
                       'needs poses from each bag (--pose-topic) or none')
    # each traverse's verification cells kept in all channels, projected once for the map
    store = concatenate([build_from_source(src, ecfg, metadata=args.metadata, topic=args.topic,
                                           label='build-map', pose_topic=args.pose_topic,
                                           max_pose_gap=args.max_pose_gap,
                                           min_spacing=args.min_spacing,
                                           min_change=args.min_change,
                                           stamp_source=args.stamp_source,
                                           thumbnails=args.thumbnails and not args.no_thumbnails,
                                           cluster=args.cluster, verify_dims=None)
                         for src in sources], MAP_DIMS)
    store.save(Path(args.output), codec=args.map_codec)
    parts = store.stats.get('traverses') or [{'keyframes': store.stats.get('keyframes', {}),
                                             'templates': store.n_templates}]
    for part in parts:
        kf = part.get('keyframes', {})
        why = ', '.join(f'{v} {k}' for k, v in kf.get('dropped', {}).items()) or 'none dropped'
        print(f'build-map: {part["source"] + ": " if "source" in part else ""}kept '
              f'{kf.get("kept", part["templates"])} of '
              f'{kf.get("frames_read", part["templates"])} frames ({why})')
    print(f'build-map: {store.segmentation.describe()}')
    poses = 'x, y, yaw' if store.yaw is not None else {'xy': 'x, y', 'latlon': 'lat, lon'}.get(
        store.position_kind, 'none')
    logging.getLogger('mpf_ros').info(
        'wrote %s: %d templates, methods %s, %.0f bytes/template, verification %s, '
        'network %s, poses %s%s',
        args.output, store.n_templates, ','.join(store.methods), store.bytes_per_template(),
        'none' if store.verification is None else
        f'{store.verification.nbytes_per_image:.0f} bytes/template',
        store.network.get('identity', '-'), poses,
        f' in frame {store.frame_ids[0]!r}' if store.frame_ids else '')
    return 0


def _evaluate(args) -> int:
    from mpf_ros.tools.evaluate import main
    return main(args)


def _bench(args) -> int:
    from mpf_ros.tools.bench import main
    return main(args)


def _demo(args) -> int:
    """The demo through the ROS node when ROS 2 is here (tools/demo_ros.py), else the core
    pipeline alone (tools/demo.py)."""
    from mpf_ros.tools import demo
    if not args.no_ros:
        if demo.ros_available():
            from mpf_ros.tools.demo_ros import main as ros_main
            return ros_main(args)
        demo.log.warning('ROS 2 (rclpy + mpf_ros_msgs) not found: running the core pipeline '
                         'only')
    return demo.main(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='python -m mpf_ros',
                                     description='Multi-Process Fusion visual place recognition')
    parser.add_argument('-v', '--verbose', action='store_true', help='debug logging')
    sub = parser.add_subparsers(dest='command', required=True)

    p = sub.add_parser('build-map', help='build a template store from a reference traverse')
    p.add_argument('source', type=Path, nargs='+',
                   help='image folder (sorted names) or rosbag2 bag; several: one map of '
                   'them all, each its own segment (a route mapped in pieces, or twice)')
    p.add_argument('-o', '--output', type=Path, required=True, help='map file to write (.npz)')
    p.add_argument('--methods', default='sad,hog,cnn,cnnd')
    p.add_argument('--metadata', type=Path, help='CSV with timestamp and x,y or lat,lon')
    p.add_argument('--topic', help='image topic when the source is a bag')
    p.add_argument('--layer', type=int, help='EfficientNet-Lite0 block for CNN/CNN-D')
    p.add_argument('--device', choices=['cpu', 'cuda'])
    p.add_argument('--cnn-backend', choices=['auto', 'torch', 'onnxruntime', 'openvino'],
                   help='what runs the bundled CNN (default auto: the fastest installed)')
    p.add_argument('--resize', choices=['pil-lanczos', 'area'])
    p.add_argument('--crop-bottom', type=int)
    p.add_argument('--preset', default='robust', help='accepted for symmetry with evaluate')
    p.add_argument('--pose-topic', help='bag topic with the poses (nav_msgs/Odometry, '
                   'geometry_msgs/PoseStamped or PoseWithCovarianceStamped, sensor_msgs/'
                   'NavSatFix), interpolated at each image stamp')
    p.add_argument('--max-pose-gap', type=float, default=1.0,
                   help='seconds: an image between two poses further apart than this gets no '
                   'pose and is dropped (default 1.0; raise it for a 1 Hz GNSS)')
    p.add_argument('--min-spacing', type=float, metavar='METRES',
                   help='keep a frame only once the robot moved this far from the last kept '
                   'one (needs poses)')
    p.add_argument('--min-change', type=float, metavar='GREY_LEVELS',
                   help='keep a frame only when its 64x32 patch-normalised thumbnail differs '
                   'from the last kept one by this mean absolute difference (0-255)')
    p.add_argument('--stamp-source', choices=['header', 'bag'], default='header',
                   help='image and pose times: header stamps (default) or recording times')
    p.add_argument('--cluster', metavar='ADDRESS|local:N',
                   help='extract on a Dask cluster: a scheduler address (tcp://host:8786) or '
                   'local:N for N local worker processes; the map is the same (byte for byte '
                   'with SOURCE_DATE_EPOCH set)')
    p.add_argument('--map-codec', choices=['compact', 'lossless'], default='compact',
                   help='compact (default, about 7.5 KB a template: HOG in 4 bits, CNN in '
                   'float16) or lossless (descriptors as extracted, about 31 KB)')
    p.add_argument('--thumbnails', action='store_true',
                   help="also store a small JPEG of each template (about 2.8 KB) for the "
                   "node's debug image")
    p.add_argument('--no-thumbnails', action='store_true',
                   help='no thumbnails (the default; kept for older scripts)')
    p.add_argument('--no-verification', action='store_true',
                   help='leave out the verification cells (core/decide/verify.py, about 12.5 KB a '
                   'template): the robust preset then matches the map unverified')
    p.set_defaults(func=_build_map)

    from mpf_ros.tools.evaluate import add_arguments
    p = sub.add_parser('evaluate', help='match a query traverse and score it against ground '
                       'truth')
    add_arguments(p)
    p.set_defaults(func=_evaluate)

    from mpf_ros.tools.bench import add_arguments as bench_args
    p = sub.add_parser('bench', help='time extraction and matching on this machine')
    bench_args(p)
    p.set_defaults(func=_bench)

    from mpf_ros.tools.bench_node import add_arguments as bench_node_args
    p = sub.add_parser('bench-node', help='latency and throughput of the ROS node at a camera '
                       'rate (needs ROS)')
    bench_node_args(p)
    p.set_defaults(func=lambda a: __import__('mpf_ros.tools.bench_node',
                                             fromlist=['main']).main(a))

    from mpf_ros.tools.fuzz import add_arguments as fuzz_args
    p = sub.add_parser('fuzz', help='malformed images and corrupted maps against the decoders, '
                       'the localizer and the map loader (--ros: the node too)')
    fuzz_args(p)
    p.set_defaults(func=lambda a: __import__('mpf_ros.tools.fuzz', fromlist=['main']).main(a))

    from mpf_ros.tools.soak import add_arguments as soak_args
    p = sub.add_parser('soak', help='the node for M minutes under a 20 Hz camera with its '
                       'lifecycle cycled and its map swapped (needs ROS)')
    soak_args(p)
    p.set_defaults(func=lambda a: __import__('mpf_ros.tools.soak', fromlist=['main']).main(a))

    from mpf_ros.tools.demo import add_arguments as demo_args
    p = sub.add_parser('demo', help='run the whole pipeline on the built-in demo route')
    demo_args(p)
    p.set_defaults(func=_demo)

    _add_bag_commands(sub)
    return parser


def _make_bag_cmd(args) -> int:
    from mpf_ros.bags import make_bag
    make_bag(Path(args.folder), Path(args.output), args.topic, args.rate, args.timestamps,
             args.storage, args.frame_id)
    return 0


def _play_bag_cmd(args) -> int:
    from mpf_ros.ros.play import main
    return main(args)


def _add_bag_commands(sub) -> None:
    """make-bag and play-bag (bags.py, ros/play.py)."""
    p = sub.add_parser('make-bag', help='convert an image folder into a rosbag2 of '
                       'sensor_msgs/Image')
    p.add_argument('folder', type=Path)
    p.add_argument('-o', '--output', type=Path, required=True, help='bag folder to create')
    p.add_argument('--topic', default='/camera/image_raw')
    p.add_argument('--rate', type=float, default=10.0, help='frames per second (default 10)')
    p.add_argument('--timestamps', type=Path, help='CSV with a timestamp column (seconds)')
    p.add_argument('--storage', choices=['mcap', 'sqlite3'], default='mcap')
    p.add_argument('--frame-id', default='camera')
    p.set_defaults(func=_make_bag_cmd)

    p = sub.add_parser('play-bag', help="publish a bag's images (like ros2 bag play)")
    p.add_argument('bag', type=Path)
    p.add_argument('--topic', help='image topic in the bag (default: the only one)')
    p.add_argument('--remap', help='publish on this topic instead')
    p.add_argument('--rate', type=float, default=1.0, help='rate factor (1 = real time)')
    p.add_argument('--hz', type=float, help='fixed publishing rate instead of the bag timing')
    p.add_argument('--wait-subscribers', type=int, default=0,
                   help='wait until this many subscribers are matched (max 30 s)')
    p.add_argument('--settle', type=float, default=1.0,
                   help='with --wait-subscribers: seconds to wait after the match before the '
                        'first image, so the subscribers have matched this publisher too')
    p.add_argument('--reliability', choices=['reliable', 'best_effort'], default='reliable')
    p.add_argument('--restamp', action='store_true', help='stamp each image with the time '
                   'it is sent (for latency measurements)')
    p.add_argument('--guarantee', action='store_true', help='deliver every image to every '
                   'matched reader, in order: a KEEP_ALL reliable writer that never overwrites '
                   'an unacknowledged image, and wait for all acknowledgements before exiting '
                   '(for evaluation replays)')
    p.set_defaults(func=_play_bag_cmd)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format='%(levelname)s %(name)s: %(message)s')
    try:
        return int(args.func(args) or 0)
    except MPFError as err:
        print(f'error: {err}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130

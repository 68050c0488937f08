"""``python -m mpf_ros demo``: the whole pipeline on the built-in demo route (no dataset needed).

Builds a map from the route's reference traverse, streams the query traverse through the
localizer frame by frame, prints a live line per second and a final summary scored against the
route's ground truth. ``--reference/--query/--gt`` run the same on a dataset instead.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from mpf_ros.core.config import ExtractorConfig, engine_config_from_preset
from mpf_ros.core.eval.demo_route import make_demo_route
from mpf_ros.core.describe.extractor import FeatureExtractor
from mpf_ros.core.localizer import Localizer
from mpf_ros.core.eval.metrics import GroundTruth, precision_text, summarise
from mpf_ros.core.map.build import build_store
from mpf_ros.tools.evaluate import pr_score, ranking

log = logging.getLogger('mpf_ros')


def frames_from_args(args):
    if args.reference is None:
        route = make_demo_route(args.places)
        names_r = [f'ref{i:05d}' for i in range(len(route.reference))]
        return route.reference, route.query, GroundTruth(route.ground_truth), names_r, 'demo'
    from mpf_ros.tools.traverse import iter_frames
    names_r, ref_frames, _ = iter_frames(Path(args.reference))
    _, q_frames, _ = iter_frames(Path(args.query))
    q_frames = list(q_frames)
    gt = GroundTruth.from_csv(args.gt, len(q_frames)) if args.gt else \
        GroundTruth.from_tolerance(len(q_frames), len(names_r), args.tolerance)
    return ref_frames, q_frames, gt, names_r, str(args.query)


def score_run(templates, quality, accepted,
              gt: GroundTruth) -> tuple[dict, int, float | None, float]:
    """Metrics of one demo run plus the precision and recall of its accepted matches.

    Returns ``(summarise(...) dict, number accepted, precision, recall)``.
    """
    s = summarise(templates, quality, gt)
    acc = [i for i, a in enumerate(accepted) if a]
    correct = sum(gt.correct(i, templates[i]) for i in acc)
    precision = correct / len(acc) if acc else None  # undefined: nothing accepted
    return s, len(acc), precision, correct / max(s['n_with_match'], 1)


def ros_available() -> bool:
    try:
        import rclpy  # noqa: F401
        from mpf_ros_msgs.msg import Match  # noqa: F401
    except ImportError:
        return False
    return True


def main(args) -> int:
    """The demo's core pipeline, without ROS (``python -m mpf_ros demo --no-ros``; cli.py
    runs tools/demo_ros.py instead when ROS 2 is here)."""
    cfg = engine_config_from_preset(args.preset, methods=args.methods, fusion=args.fusion)
    ecfg = ExtractorConfig(methods=cfg.methods)
    t0 = time.perf_counter()
    extractor = FeatureExtractor(ecfg)
    ref_frames, q_frames, gt, names, label = frames_from_args(args)
    store = build_store(ref_frames, extractor, names, source=label)
    if args.map:
        store.save(Path(args.map))
    log.info('map: %d templates (%s) built in %.1f s', store.n_templates,
             ','.join(store.methods), time.perf_counter() - t0)
    loc = Localizer(store, cfg, extractor=extractor)
    results, latency = [], []
    last_print = time.perf_counter()
    for i, frame in enumerate(q_frames):
        t1 = time.perf_counter()
        r = loc.process(frame)
        latency.append((time.perf_counter() - t1) * 1000.0)
        results.append(r)
        now = time.perf_counter()
        if now - last_print >= 1.0:
            last_print = now
            ok = 'correct' if gt.correct(i, r.template) else 'wrong'
            print(f'frame {i:4d}: template {r.template:4d} ({ok}) quality {r.quality:.3f} '
                  f'confidence {r.confidence:.3f} '
                  f'{"accepted" if r.accepted else "rejected"}  seq {r.sequence_length:2d}  '
                  f'{latency[-1]:.0f} ms', flush=True)
    s, n_accepted, precision, recall = score_run(
        [r.template for r in results],
        ranking(pr_score(cfg), [r.localized for r in results], [r.quality for r in results],
                [r.confidence for r in results]),
        [r.accepted for r in results], gt)
    summary = {
        'frames': len(results), 'localized': sum(r.localized for r in results),
        'accepted': n_accepted, 'precision': precision, 'recall': recall,
        'accept_threshold': cfg.accept_threshold, 'accepted_when': cfg.acceptance_rule(),
        'recall_at_1': s['recall_at_1'],
        'auc': s['auc'], 'max_f1': s['max_f1'], 'recall_at_100p': s['recall_at_100p'],
        'latency_ms_median': float(np.median(latency)),
        'latency_ms_p95': float(np.percentile(latency, 95)),
        'methods': list(cfg.methods), 'fusion': cfg.fusion,
    }
    print(f'summary: {summary["frames"]} frames, {summary["accepted"]} accepted matches, '
          f'precision {precision_text(precision, n_accepted)}, recall {recall:.3f} at '
          f'{cfg.acceptance_rule()}; '
          f'R@1 {s["recall_at_1"]:.3f}, AUC {s["auc"]:.3f}, '
          f'R@100%P {s["recall_at_100p"]:.3f}; latency median {summary["latency_ms_median"]:.1f}'
          f' ms, p95 {summary["latency_ms_p95"]:.1f} ms')
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0


def add_arguments(p) -> None:
    p.add_argument('--places', type=int, default=240, help='length of the demo route')
    p.add_argument('--methods', default='sad,hog,cnn,cnnd')
    p.add_argument('--fusion', choices=['none', 'mpf', 'mpf-code', 'weighted'])
    p.add_argument('--preset', default='robust', help='engine preset (robust, paper)')
    p.add_argument('--reference', type=Path, help='run on a dataset: reference image folder')
    p.add_argument('--query', type=Path, help='query image folder')
    p.add_argument('--gt', type=Path, help='ground truth CSV for --query')
    p.add_argument('--tolerance', type=int, default=2)
    p.add_argument('--map', type=Path, help='also save the map built here')
    p.add_argument('--json', type=Path, help='write the summary as JSON')
    p.add_argument('--no-ros', action='store_true', help='run the core pipeline in this '
                   'process instead of through the ROS node')
    p.add_argument('--hz', type=float, default=10.0, help='replay rate of the query bag (ROS)')

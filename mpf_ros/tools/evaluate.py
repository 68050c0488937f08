"""``python -m mpf_ros evaluate``: run a query traverse against a map and score it."""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from mpf_ros.core.config import CNN_RUNTIMES, EngineConfig, parse_free_speeds, parse_speeds
from mpf_ros.core.sequence.engine import MatchResult
from mpf_ros.core.errors import MPFError
from mpf_ros.core.localizer import Localizer
from mpf_ros.core.eval.metrics import (GroundTruth, interval_coverage, precision_text,
                                       read_positions_csv, summarise)
from mpf_ros.core.map.store import TemplateStore
from mpf_ros.core.decide.posterior import INTERVAL_LEVEL
from mpf_ros.tools import speed_protocol
from mpf_ros.tools.traverse import is_store

log = logging.getLogger('mpf_ros')


@dataclass
class RunOutput:
    results: list[MatchResult]
    match_ms: float
    extract_ms: float
    active: float | None = None  # fast path: mean templates scored a frame
    unverified: list | None = None  # the engine's own results, before verification
    verify_ms: float | None = None  # verification's mean milliseconds a frame
    products: str | None = None  # what multiplied HOG and CNN (Localizer.products)


def run_on_descriptors(ref: TemplateStore, query: TemplateStore, config: EngineConfig,
                       baseline: str | None = None, hog_storage: str = 'int8',
                       search: str = 'exact', fast_options=None,
                       runtime: str | None = None) -> RunOutput:
    """Stream every query frame's stored descriptors through a ``Localizer`` (``runtime``:
    the CNN runtime whose products it matches with, as the node would; None: auto)."""
    loc = Localizer(ref, config, baseline=baseline, hog_storage=hog_storage,
                    load_extractor=False, search=search, fast_options=fast_options,
                    runtime=runtime)
    ref.check_compatible(query.extractor, query.network or None, loc.methods,
                         query.frame_size)
    results = []
    active = []
    cells = query.verification if loc.verifier is not None else None
    if loc.verifier is not None and cells is None:
        log.warning('the query holds no verification cells: its matches are not verified')
    unverified, verify_ms = [], []
    t0 = time.perf_counter()
    for i in range(query.n_templates):
        desc = {m: query.descriptors[m][i] for m in loc.methods}
        if cells is not None:
            desc['cells'] = cells.channel_rows(i)
        results.append(loc.process_descriptors(desc))
        if cells is not None:
            unverified.append(loc.last_unverified)
            verify_ms.append(loc.timing['verify_ms'])
        if loc.fast is not None:
            active.append(loc.fast.last_active)
    match_ms = (time.perf_counter() - t0) * 1000.0 / max(query.n_templates, 1)
    return RunOutput(results, match_ms, float(query.stats.get('extract_ms_mean', float('nan'))),
                     float(np.mean(active)) if active else None,
                     unverified if cells is not None else None,
                     float(np.mean(verify_ms)) if verify_ms else None, loc.products)


def load_ground_truth(args, ref: TemplateStore, query: TemplateStore) -> GroundTruth:
    n_q, n_r = query.n_templates, ref.n_templates
    if args.tolerance is not None:
        return GroundTruth.from_tolerance(n_q, n_r, args.tolerance)
    if args.gt is None:
        raise MPFError('give --gt FILE (query_index,reference_indices CSV or a positions CSV '
                       'with --radius) or --tolerance N')
    with open(args.gt) as f:
        head = f.readline().strip().lower()
    if head.startswith('query_index'):
        return GroundTruth.from_csv(args.gt, n_q)
    if args.radius is None:
        raise MPFError(f'{args.gt} looks like a positions CSV ({head}); give --radius METRES')
    q_pos, kind = read_positions_csv(args.gt)
    if args.ref_positions is not None:
        r_pos, _ = read_positions_csv(args.ref_positions)
    elif ref.positions is not None:
        r_pos = ref.positions
    else:
        raise MPFError('positions ground truth needs reference positions: --ref-positions FILE '
                       'or a map built with --metadata')
    return GroundTruth.from_positions(r_pos, q_pos, args.radius, kind)


def pr_score(cfg) -> str:
    """What a run's precision-recall curve sweeps by default: what its ``accepted`` uses."""
    return 'confidence' if cfg.accept_on == 'confidence' else 'quality'


def ranking(score: str, localized, quality, confidence) -> list[float]:
    """The per-frame value the precision-recall curve sweeps, lower first: the quality
    (``score='quality'``, the paper) or ``1 - confidence`` (``'confidence'``); NaN where the
    frame was not localized."""
    if score == 'confidence':
        return [1.0 - float(c) if ok else float('nan') for ok, c in zip(localized, confidence)]
    return [float(q) if ok else float('nan') for ok, q in zip(localized, quality)]


def score_matches(templates, localized, quality, confidence, accepted, gt: GroundTruth,
                  convention: str, score: str = 'quality') -> dict:
    """``summarise`` over ``ranking(score, ...)`` plus ``accepted_metrics``: the metrics of one
    run, from per-frame lists (engine results or recorded Match messages)."""
    summary = summarise(templates, ranking(score, localized, quality, confidence), gt,
                        convention)
    summary.update(accepted_metrics(templates, [bool(ok and a) for ok, a in
                                                zip(localized, accepted)], gt, convention))
    summary['pr_score'] = score
    return summary


def report(results: Sequence[MatchResult], gt: GroundTruth, convention: str,
           score: str = 'quality') -> dict:
    """Metrics of one run. The precision-recall curve sweeps the quality (``score='quality'``,
    lower is better, the paper) or the confidence (``'confidence'``, higher is better);
    ``precision_at_threshold`` / ``recall_at_threshold`` are those of ``accepted`` as the
    engine decided it at its configured threshold."""
    return score_matches([r.template for r in results], [r.localized for r in results],
                         [r.quality for r in results], [r.confidence for r in results],
                         [r.accepted for r in results], gt, convention, score)


def accepted_metrics(templates, accepted, gt: GroundTruth, convention: str) -> dict:
    """Precision and recall of the ``accepted`` flags (the decision a navigation stack acts
    on), in the recall ``convention`` of the precision-recall curve."""
    ok = [a and gt.correct(i, int(t)) for i, (a, t) in enumerate(zip(accepted, templates))]
    n_acc, n_ok = sum(accepted), sum(ok)
    if convention == 'code':
        rejected = sum(1 for i, a in enumerate(accepted) if not a and gt.has_match(i))
        recall = n_ok / max(n_ok + rejected, 1)
    else:
        recall = n_ok / max(sum(gt.has_match(i) for i in range(len(templates))), 1)
    # undefined where nothing was accepted: None (null in the JSON), never a perfect 1.0
    return {'precision_at_threshold': n_ok / n_acc if n_acc else None,
            'recall_at_threshold': recall, 'n_accepted': n_acc,
            'n_accepted_wrong': n_acc - n_ok}


def plot_pr(curves: dict[str, dict], path: Path, title: str) -> None:
    """A precision-recall figure (one line per run) fit for a paper."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(4.8, 4.0), dpi=150)
    styles = ['-', '--', '-.', ':']
    for i, (label, summary) in enumerate(curves.items()):
        pts = summary['pr_points']
        r = [0.0] + [p['recall'] for p in pts]
        p = [pts[0]['precision'] if pts else 1.0] + [p['precision'] for p in pts]
        ax.plot(r, p, styles[i % 4], lw=1.6,
                label=f'{label} (AUC {summary["auc"]:.2f}, F1 {summary["max_f1"]:.2f})')
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel('Recall')
    ax.set_ylabel('Precision')
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc='lower left')
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def evaluate_recorded(args) -> int:
    """Score /mpf/match messages recorded in a bag (for example by ``ros2 bag record``)."""
    from mpf_ros.bags import read_match_messages
    msgs = read_match_messages(Path(args.matches_bag), args.matches_topic)
    n = len(msgs)
    if args.tolerance is not None:
        if args.n_templates is None:
            raise MPFError('--tolerance with --matches-bag needs --n-templates')
        gt = GroundTruth.from_tolerance(n, args.n_templates, args.tolerance)
    elif args.gt is not None:
        gt = GroundTruth.from_csv(args.gt, n)
    else:
        raise MPFError('--matches-bag needs --gt FILE or --tolerance N')
    score = getattr(args, 'pr_score', None) or 'quality'
    if score == 'confidence' and not all(hasattr(m, 'confidence') for m in msgs):
        raise MPFError('--pr-score confidence: these Match messages have no confidence '
                       'field (recorded before it was added)')
    summary = score_matches([int(m.template_index) for m in msgs],
                            [bool(m.localized) for m in msgs], [m.quality for m in msgs],
                            [getattr(m, 'confidence', float('nan')) for m in msgs],
                            [bool(m.accepted) for m in msgs], gt, args.recall, score)
    summary.update({'label': f'recorded {args.matches_topic}', 'matches_bag': str(
        args.matches_bag), 'ms_per_frame': float('nan')})
    print(f'recorded: R@1 {summary["recall_at_1"]:.3f}  AUC {summary["auc"]:.3f}  maxF1 '
          f'{summary["max_f1"]:.3f}  R@100P {summary["recall_at_100p"]:.3f}  ({n} queries)')
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    if args.plot:
        plot_pr({summary['label']: summary}, Path(args.plot), Path(args.matches_bag).name)
    return 0


def traverses(args, cfg: EngineConfig):
    """``(map, query, ground truth, schedule)`` as evaluate's arguments ``args`` make them for
    ``cfg``: both traverses' descriptors (extracted, or from the cache), the query's transform
    and speed protocol applied, the ground truth following it, the map in its codec."""
    from mpf_ros.tools.traverse import extractor_config, load_or_build
    ecfg = extractor_config(cfg.methods if args.baseline is None else ('sad',),
                            layer=args.layer, device=args.device, resize=args.resize,
                            crop_bottom=args.crop_bottom, runtime=args.cnn_backend)
    cache = Path(args.cache) if args.cache else None
    ref = load_or_build(Path(args.reference), ecfg, None, cache, args.topic, 'reference')
    transform, variant = speed_protocol.query_transform(args)
    query = load_or_build(Path(args.query), ecfg, None, cache, args.topic, 'query',
                          transform=transform, variant=variant)
    schedule = speed_protocol.schedule_for(args, query.n_templates, query)
    gt = load_ground_truth(args, ref, query)
    query_source = None if is_store(Path(args.query)) else Path(args.query)
    ref, query, gt = speed_protocol.apply(ref, query, gt, args, query_source, args.topic,
                                          schedule=schedule)
    if args.map_codec == 'compact' and ref.codec != 'compact':
        ref = compact_copy(ref)
    return ref, query, gt, schedule


def main(args) -> int:
    if args.matches_bag:
        return evaluate_recorded(args)
    if not args.reference or not args.query:
        raise MPFError('evaluate needs --reference and --query (or --matches-bag)')
    from mpf_ros.core.config import engine_config_from_preset
    speed_protocol.validate(args)  # refuse bad values before any extraction
    cfg = engine_config_from_preset(
        args.preset, methods=args.methods, fusion=args.fusion, r_window=args.r_window,
        s_min=args.s_min, s_max=args.s_max, q_t=args.q_t, v_max=args.v_max,
        accept_threshold=args.accept_threshold, dynamic_rule=args.dynamic_rule,
        quality_source=args.quality_source, o_thresh=args.o_thresh,
        contrast_window=args.contrast_window, normalisation=args.normalisation,
        quality_measure=args.quality_measure, template_standardise=args.template_standardise,
        template_prior=args.template_prior, step_penalty=args.step_penalty,
        reference_speed=args.reference_speed,
        stationary_discount=args.stationary_discount, motion_model=args.motion_model,
        speed_classes=args.speed_classes, speed_free_min=args.speed_free_min,
        speed_free_classes=args.speed_free_classes,
        speed_change_cost=args.speed_change_cost,
        speed_jitter_cost=args.speed_jitter_cost, stop_view_cost=args.stop_view_cost,
        view_evidence=args.view_evidence, move_view_cost=args.move_view_cost,
        move_view_span=args.move_view_span,
        stay_view_cost=args.stay_view_cost,
        stationary_by_evidence=args.stationary_by_evidence,
        confidence_temperature=args.confidence_temperature,
        confidence_radius=args.confidence_radius, accept_on=args.accept_on,
        match_on=args.match_on,
        accept_confidence=args.accept_confidence,
        accept_min_evidence=args.accept_min_evidence,
        accept_continuity=args.accept_continuity, hindsight_frames=args.hindsight_frames,
        hindsight_horizon=args.hindsight_horizon, verify=args.verify)
    ref, query, gt, schedule = traverses(args, cfg)
    out = run_on_descriptors(ref, query, cfg, args.baseline, args.hog_storage, args.search,
                             fast_options(args), args.cnn_backend)
    score = args.pr_score or ('quality' if args.baseline else pr_score(cfg))
    summary = report(out.results, gt, args.recall, score)
    label = 'seqslam' if args.baseline else \
        f'{",".join(cfg.methods)} fusion={cfg.fusion} preset={args.preset}'
    summary['breakdown'] = frame_breakdown(out.results, gt, ref, schedule, args)
    summary.update(interval_coverage(
        [(r.interval_low, r.interval_high) if r.localized and r.interval_low >= 0 else None
         for r in out.results], gt, INTERVAL_LEVEL))
    if out.unverified is not None:
        plain = report(out.unverified, gt, args.recall, score)
        summary['unverified'] = {k: plain[k] for k in (
            'recall_at_1', 'recall_at_100p', 'auc', 'max_f1', 'precision_at_threshold',
            'recall_at_threshold', 'n_accepted', 'n_accepted_wrong')}
        summary['n_verified'] = sum(r.verified for r in out.results)
        summary['verify_ms_per_frame'] = out.verify_ms
    summary.update({
        'label': label, 'reference': str(args.reference), 'query': str(args.query),
        'methods': list(cfg.methods) if not args.baseline else ['sad'],
        'fusion': cfg.fusion, 'baseline': args.baseline, 'preset': args.preset,
        'engine': cfg.to_dict(), 'extractor': ref.extractor.to_dict(),
        'network': ref.network, 'hog_storage': args.hog_storage,
        'cnn_backend': args.cnn_backend or 'auto', 'products': out.products,
        'search': args.search, 'fast_options': fast_options(args), 'map_codec': args.map_codec,
        'matching_ms_per_frame': out.match_ms, 'extraction_ms_per_frame': out.extract_ms,
        'ms_per_frame': out.match_ms + (out.extract_ms if np.isfinite(out.extract_ms) else 0.0),
        'n_templates': ref.n_templates, **speed_protocol.describe(args),
        'matches': [{'frame': r.frame, 'source_frame': int(schedule.source[r.frame]),
                     'template': r.template,
                     'quality': r.quality if r.localized else None,
                     'confidence': _finite(r.confidence) if r.localized else None,
                     'speed': _finite(r.speed) if r.localized else None,
                     'revision_rate': _finite(r.revision_rate) if r.localized else None,
                     'accepted': r.accepted, 'sequence_length': r.sequence_length,
                     'status': r.status, 'off_route': r.off_route, 'verified': r.verified,
                     'verify_ratio': _finite(r.verify_ratio),
                     'interval': [r.interval_low, r.interval_high] if r.localized and
                     r.interval_low >= 0 else None,
                     'path': [int(k) for k in r.path]}
                    for r in out.results],
    })
    p_text = precision_text(summary['precision_at_threshold'], summary['n_accepted'])
    print(f'{label}: R@1 {summary["recall_at_1"]:.3f}  AUC {summary["auc"]:.3f}  '
          f'maxF1 {summary["max_f1"]:.3f}  R@100P {summary["recall_at_100p"]:.3f}  '
          f'accepted: P {p_text} R '
          f'{summary["recall_at_threshold"]:.3f} ({summary["n_accepted"]} accepted, '
          f'{summary["n_accepted_wrong"]} wrong)  '
          f'({summary["n_queries"]} queries, {summary["ms_per_frame"]:.1f} ms/frame)')
    if out.unverified is not None:
        u = summary['unverified']
        print(f'  verified {summary["n_verified"]} frames ({out.verify_ms:.1f} ms/frame); '
              f'unverified: R@1 {u["recall_at_1"]:.3f}  accepted: P '
              f'{precision_text(u["precision_at_threshold"], u["n_accepted"])} R '
              f'{u["recall_at_threshold"]:.3f} '
              f'({u["n_accepted"]} accepted, {u["n_accepted_wrong"]} wrong)')
    if args.breakdown:
        print(breakdown_table(summary['breakdown']))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1))
    if args.plot:
        plot_pr({label: summary}, Path(args.plot), f'{Path(args.query).name} vs '
                f'{Path(args.reference).name}')
    return 0


def frame_breakdown(results: Sequence[MatchResult], gt: GroundTruth, ref: TemplateStore,
                    schedule, args) -> list[dict]:
    """``speeds.breakdown`` of one run: by the robot's speed (times the mapping speed, so a
    reference stride K shows as 1/K), by frames since a speed change, and on featureless
    against textured places of the map (where it changes by less than ``motion.MOVE_FREE``
    of its median step; needs the sad method)."""
    speed = None
    if schedule.speed is not None:
        speed = np.asarray(schedule.speed, np.float64) / int(args.reference_stride)
    return results_breakdown(results, gt, speed, map_featureless(ref, gt))


def results_breakdown(results: Sequence[MatchResult], gt: GroundTruth, speed, featureless
                      ) -> list[dict]:
    """``speeds.breakdown`` of an engine's results (``evaluate`` and the sweep's cells)."""
    from mpf_ros.core.eval.speeds import breakdown
    return breakdown([r.template for r in results], [r.localized for r in results],
                     [r.accepted for r in results], gt, speed, featureless)


def map_featureless(ref: TemplateStore, gt: GroundTruth) -> np.ndarray | None:
    """``speeds.featureless_frames`` of a run against the map ``ref``: where the map changes
    by less than ``motion.MOVE_FREE`` of its median step; None without the sad method."""
    from mpf_ros.core.sequence.motion import MOVE_FREE, store_local_steps
    from mpf_ros.core.eval.speeds import featureless_frames
    local = store_local_steps(ref)
    return None if local is None else featureless_frames(gt, local, MOVE_FREE)


def breakdown_table(rows: list[dict]) -> str:
    """The ``breakdown`` rows as the text ``evaluate --breakdown`` prints."""
    width = max([len('frames')] + [len(r['group']) for r in rows])
    lines = [f"{'frames':<{width}}      n  R@1    accepted (wrong)"]
    for r in rows:
        r1 = '  -  ' if r['recall_at_1'] is None else f"{r['recall_at_1']:.3f}"
        lines.append(f"{r['group']:<{width}} {r['n_frames']:>6}  {r1}  {r['n_accepted']:>6} "
                     f"({r['n_accepted_wrong']})")
    return '\n'.join(lines)


def fast_options(args) -> dict:
    """The fast path's sizes given on the command line (the defaults of ``core/sequence/fast.py``
    otherwise)."""
    return {k: getattr(args, k) for k in ('candidates', 'sample', 'beam', 'coarse_dims',
                                          'wide_candidates')
            if getattr(args, k, None) is not None}


def compact_copy(store: TemplateStore) -> TemplateStore:
    """The map as ``build-map`` stores it by default (``--map-codec compact``): saved and
    loaded again, so the run sees exactly the descriptors a compact map holds."""
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        store.save(Path(tmp) / 'map.npz', codec='compact')
        return TemplateStore.load(Path(tmp) / 'map.npz', mmap=False)


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected an integer >= 1, got {text!r}') from None
    if v < 1:
        raise argparse.ArgumentTypeError(f'expected an integer >= 1, got {v}')
    return v


def add_search_arguments(p) -> None:
    p.add_argument('--search', choices=['exact', 'fast', 'auto'], default='exact',
                   help='exact: every template every frame (default); fast: a candidate set '
                   'per frame (core/sequence/fast.py); auto: fast from 30000 templates on')
    p.add_argument('--candidates', type=_positive, help='fast path: templates taken from the '
                   'coarse index per frame (default 256)')
    p.add_argument('--sample', type=_positive, help='fast path: random templates scored '
                   'every frame for the statistics over the map (default 512)')
    p.add_argument('--beam', type=_positive, help='fast path: best templates whose '
                   'successors stay in the set (default 128)')
    p.add_argument('--wide-candidates', type=_positive, help='fast path, robust preset: '
                   "candidates while the previous frame's confidence is below 0.5 (default "
                   '1024)')
    p.add_argument('--coarse-dims', type=_positive, help='fast path: principal components '
                   'of the coarse index (default 64)')


def add_arguments(p) -> None:
    p.add_argument('--reference', help='reference image folder, bag or map file')
    p.add_argument('--query', help='query image folder, bag or descriptor file')
    p.add_argument('--matches-bag', type=Path, help='score recorded mpf_ros_msgs/Match '
                   'messages of this bag instead of running the matcher')
    p.add_argument('--matches-topic', default='/mpf/match')
    p.add_argument('--n-templates', type=int, help='map size, for --tolerance with '
                   '--matches-bag')
    p.add_argument('--gt', type=Path, help='ground truth CSV: query_index,reference_indices; '
                   'or a positions CSV (x,y or lat,lon) with --radius')
    p.add_argument('--tolerance', type=int, help='frame-aligned ground truth, +-N frames')
    speed_protocol.add_arguments(p)
    p.add_argument('--radius', type=float, help='metres, for a positions ground truth')
    p.add_argument('--ref-positions', type=Path, help='reference positions CSV (x,y or lat,lon)')
    p.add_argument('--methods', default='sad,hog,cnn,cnnd', help='comma separated subset of '
                   'sad,hog,cnn,cnnd')
    p.add_argument('--fusion', choices=['none', 'mpf', 'mpf-code', 'weighted'], default=None,
                   help='none: sum all methods; mpf: paper rule (default); mpf-code: the '
                   "authors' later code rule; weighted: soft distinctiveness weights")
    p.add_argument('--baseline', choices=['seqslam'], help='run the SeqSLAM baseline instead')
    p.add_argument('--preset', default='robust', help='named engine preset: robust (default), '
                   'paper (the paper) or robust-window (an earlier robust preset)')
    p.add_argument('--recall', choices=['standard', 'code'], default='standard',
                   help='recall convention (REFERENCE.md section 5)')
    p.add_argument('--json', type=Path, help='write the metrics as JSON')
    p.add_argument('--plot', type=Path, help='write a precision-recall figure (PNG)')
    p.add_argument('--breakdown', action='store_true',
                   help='also print R@1 and the accepted matches by the robot\'s speed, by '
                   'frames since a speed change and on featureless against textured places '
                   '(the JSON always holds them, key "breakdown")')
    p.add_argument('--topic', help='image topic when a traverse is a bag')
    p.add_argument('--cache', help='folder to cache extracted descriptors in')
    p.add_argument('--device', choices=['cpu', 'cuda'], help='CNN device')
    p.add_argument('--cnn-backend', choices=CNN_RUNTIMES, help='what runs the bundled CNN: '
                   'auto (default: the fastest installed), torch, onnxruntime or openvino; '
                   'the descriptor cache does not tell them apart (the same network)')
    p.add_argument('--layer', type=int, help='EfficientNet-Lite0 block for CNN/CNN-D')
    p.add_argument('--resize', choices=['pil-lanczos', 'area'])
    p.add_argument('--crop-bottom', type=int, help='rows removed from the bottom of each frame')
    p.add_argument('--hog-storage', choices=['int8', 'float32'], default='int8')
    add_search_arguments(p)
    p.add_argument('--map-codec', choices=['lossless', 'compact'], default='lossless',
                   help='how the reference map is stored: lossless (default here: the '
                   'descriptors as extracted) or compact (what build-map writes by default)')
    g = p.add_argument_group('research settings', 'override one value of the preset, for studies and ablations (experiments/); the node does not read them: its engine is the preset\'s')
    for name, typ in (('--r-window', int), ('--s-min', int), ('--s-max', int), ('--q-t', float),
                      ('--v-max', int), ('--accept-threshold', float)):
        g.add_argument(name, type=typ)
    g.add_argument('--dynamic-rule', choices=['drop', 'abs'])
    g.add_argument('--o-thresh', type=float, help='observation floor threshold (paper 0.5)')
    g.add_argument('--contrast-window', type=int, help='local contrast enhancement window')
    g.add_argument('--normalisation', choices=['minmax', 'robust'])
    g.add_argument('--quality-measure', choices=['path', 'sequence'])
    g.add_argument('--template-standardise', action=argparse.BooleanOptionalAction, default=None,
                   help='z-score each template over the query frames so far')
    g.add_argument('--template-prior', type=float, help='prior of the template statistics, '
                   'in frames')
    g.add_argument('--step-penalty', type=float, help='log cost per template/frame away from '
                   'the reference speed (paper 0)')
    g.add_argument('--reference-speed', type=float, help='templates per query frame at the usual '
                   'speed: the unit of the speed classes (robust), or the centre of the step '
                   'penalty (robust-window); default 1')
    g.add_argument('--stationary-discount', type=float, help='trust a sequence by its '
                   'distinct templates: a path over fewer than this x tau of them is '
                   'discounted (0 = off, paper; robust 0.5)')
    g.add_argument('--quality-source', choices=['emission', 'viterbi'])
    add_engine_arguments(g)


def free_list(text: str) -> tuple[float, ...]:
    """``speed_list``, or ``all`` (every class free: the empty tuple)."""
    try:
        return parse_free_speeds(text)
    except (ValueError, ZeroDivisionError) as err:
        raise argparse.ArgumentTypeError(f"expected 'all' or comma-separated numbers or "
                                         f'fractions such as 0,1/2,1, got {text!r}') from err


def speed_list(text: str) -> tuple[float, ...]:
    """Comma-separated speeds, each a number or a fraction (``0,1/3,0.5,1``)."""
    try:
        return parse_speeds(text)
    except (ValueError, ZeroDivisionError) as err:
        raise argparse.ArgumentTypeError(f'expected comma-separated numbers or fractions '
                                         f'such as 0,1/3,0.5,1, got {text!r}') from err


def add_engine_arguments(p) -> None:
    """The velocity-state model and confidence options."""
    p.add_argument('--motion-model', choices=['window', 'speed'], help="window: the paper's "
                   'flat window of 0..V_max steps over a dynamic-length sequence; speed: the '
                   'velocity-state HMM (robust preset)')
    p.add_argument('--speed-classes', type=speed_list, help='speed classes of the velocity-state '
                   'model, templates per frame, comma separated, fractions such as 1/3 allowed '
                   '(default: the preset\'s)')
    p.add_argument('--speed-free-min', type=float, help='moving speed classes slower than '
                   'this are entered only from their neighbouring classes (a robot slows to a '
                   'crawl through half speed); 0: none')
    p.add_argument('--speed-free-classes', type=free_list, metavar='V,V,...|all',
                   help='the speed classes a path may change to from any class at once; every '
                   'other class (the crawl, the thirds, 5/2, 7/2, 4x and 5x) only from the '
                   "classes beside it; 'all': every class up to 3x (default: the preset's, "
                   '0,1/2,1,3/2,2,3)')
    p.add_argument('--speed-change-cost', type=float, help='log cost of a change of speed '
                   'class')
    p.add_argument('--speed-jitter-cost', type=float, help='log cost of a step one template '
                   "off the class's speed")
    p.add_argument('--stop-view-cost', type=float, help='log cost per frame of the '
                   "velocity-state model's stationary states while the view changes by more "
                   'than a map step (robust 2, 0 = off; core/sequence/motion.py)')
    p.add_argument('--view-evidence', action=argparse.BooleanOptionalAction, default=None,
                   help='count each frame as min(1, view change) frames of evidence and fade '
                   "the velocity-state model's memory by as much (robust on; core/sequence/motion.py)")
    p.add_argument('--move-view-cost', type=float, help='log cost per frame of the moving '
                   'states of a template while the view changed by less than a quarter of '
                   'what the map changes there (robust 2, 0 = off; core/sequence/motion.py)')
    p.add_argument('--move-view-span', action=argparse.BooleanOptionalAction, default=None,
                   help="charge a moving state against what the map changes over the state's "
                   'own step into the template, not at the template alone (a path that '
                   'coasts into a stretch where the map stood still is charged too; robust '
                   'on; core/sequence/motion.py)')
    p.add_argument('--stay-view-cost', type=float, help='log cost per frame of a stationary '
                   'state that was stationary the frame before too while the view changed by '
                   'more than a map step over those two frames (robust 2, 0 = off; '
                   'core/sequence/motion.py)')
    p.add_argument('--confidence-temperature', type=float, help='temperature of the posterior '
                   'confidence (default 0.30 in every preset; robust: fitted '
                   'leave-one-dataset-out with the hindsight discount)')
    p.add_argument('--confidence-radius', type=int, help='templates either side of the match '
                   'whose posterior mass is the confidence (default 1)')
    p.add_argument('--accept-on', choices=['quality', 'confidence'], help='what accepted '
                   'means: quality <= --accept-threshold (paper) or confidence >= '
                   '--accept-confidence (robust)')
    p.add_argument('--match-on', choices=['path', 'window', 'window-at-stop'],
                   help="which template is reported: the best path's end (path, paper), the "
                   'template whose +-confidence-radius window holds the most posterior mass '
                   '(window), or that only while the path stands still and the view barely '
                   'changed (window-at-stop); window needs --motion-model speed (default: path)')
    p.add_argument('--accept-confidence', type=float, help='confidence a match needs to be '
                   'accepted, 0..1 (with --accept-on confidence)')
    p.add_argument('--accept-min-evidence', type=float, metavar='FRAMES', help='accept only '
                   'once the traverse holds this many frames of evidence (robust 10, paper 0)')
    p.add_argument('--stationary-by-evidence', action=argparse.BooleanOptionalAction,
                   default=None, help="count a standing path's frames by the evidence they "
                   'held in the stationary discount: a stopped robot keeps its confidence '
                   '(robust on, paper off)')
    p.add_argument('--accept-continuity', action=argparse.BooleanOptionalAction, default=None,
                   help='accept only a match that continues the previous frame\'s match at the '
                   "path's speed, to within one template (robust on, paper off)")
    p.add_argument('--hindsight-frames', type=int, metavar='K', help='check every match again '
                   'K frames later against the best path then, and discount the confidence by '
                   'the share of matches it revised (robust 10, 0 = off; confidence.Hindsight)')
    p.add_argument('--verify', action=argparse.BooleanOptionalAction, default=None,
                   help='verify the matches geometrically against the map\'s dense CNN cells '
                   '(core/decide/verify.py; robust on, paper off). The JSON holds the same run\'s '
                   'figures without it under "unverified"')
    p.add_argument('--hindsight-horizon', type=float, metavar='MATCHES', help='how many recent '
                   'matches that share is averaged over (exponentially; default 100)')
    p.add_argument('--pr-score', choices=['quality', 'confidence'], help='what the '
                   'precision-recall curve sweeps (default: what accepted uses)')

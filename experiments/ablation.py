"""``python -m experiments.ablation``: each beyond-the-paper change alone and together, per dataset.

Every row is also an ``evaluate`` command line (printed in the table). Here the distance
vectors of every query frame are computed once per dataset (the same matchers ``evaluate``
uses), and each row streams them through its own ``MPFEngine``: the results are those of
``evaluate`` with the row's flags, and a row costs only the engine's time.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from mpf_ros.core.config import ALL_METHODS, EngineConfig, engine_config_from_preset
from mpf_ros.core.sequence.engine import (MAP_STEPS, VIEW_CHANGE, VIEW_CHANGE2, engine_for,
                                 frame_inputs)
from mpf_ros.core.sequence.motion import ViewChange
from mpf_ros.core.localizer import Localizer
from mpf_ros.tools.evaluate import plot_pr, pr_score, report, run_on_descriptors

#: (label, preset, overrides, evaluate flags)
ROWS: list[tuple[str, str, dict, str]] = [
    ('paper (MPF, all four)', 'paper', {}, '--preset paper'),
    ('+ no observation floor', 'paper', {'o_thresh': 0.0}, '--o-thresh 0'),
    ('+ V_max 2 (not kept)', 'paper', {'v_max': 2}, '--v-max 2'),
    ('+ template standardisation', 'paper', {'template_standardise': True,
                                             'template_prior': 100.0},
     '--template-standardise --template-prior 100'),
    ('+ sequence quality', 'paper', {'quality_measure': 'sequence'},
     '--quality-measure sequence'),
    ('+ step penalty 0.5', 'paper', {'step_penalty': 0.5}, '--step-penalty 0.5'),
    ('+ stationary discount 0.5', 'paper', {'stationary_discount': 0.5},
     '--stationary-discount 0.5'),
    ('+ velocity-state model', 'paper', {'motion_model': 'speed'}, '--motion-model speed'),
    ('+ accepted on confidence', 'paper', {'accept_on': 'confidence'},
     '--accept-on confidence'),
    ('+ weighted fusion (not kept)', 'paper', {'fusion': 'weighted'}, '--fusion weighted'),
    ('+ local contrast 10 (not kept)', 'paper', {'contrast_window': 10}, '--contrast-window 10'),
    ('+ robust normalisation (not kept)', 'paper', {'normalisation': 'robust'},
     '--normalisation robust'),
    ("the robust-window preset", 'robust-window', {}, '--preset robust-window'),
    ('**robust preset**', 'robust', {}, '--preset robust'),
    ('robust without no-floor', 'robust', {'o_thresh': 0.5}, '--preset robust --o-thresh 0.5'),
    ('robust without template standardisation', 'robust', {'template_standardise': False},
     '--preset robust --no-template-standardise'),
    ('robust without stationary discount', 'robust', {'stationary_discount': 0.0},
     '--preset robust --stationary-discount 0'),
    ('robust without the view-change cue', 'robust',
     {'stop_view_cost': 0.0, 'view_evidence': False, 'move_view_cost': 0.0,
      'stay_view_cost': 0.0},
     '--preset robust --stop-view-cost 0 --no-view-evidence --move-view-cost 0 '
     '--stay-view-cost 0'),
    ('robust without the changing-view charge', 'robust', {'stop_view_cost': 0.0},
     '--preset robust --stop-view-cost 0'),
    ('robust without evidence by view change', 'robust', {'view_evidence': False},
     '--preset robust --no-view-evidence'),
    ('robust without the still-view charge', 'robust', {'move_view_cost': 0.0},
     '--preset robust --move-view-cost 0'),
    ('robust without the two-frame stop charge', 'robust', {'stay_view_cost': 0.0},
     '--preset robust --stay-view-cost 0'),
    ("robust with the paper's window (+ step penalty)", 'robust',
     {'motion_model': 'window', 'step_penalty': 0.5},
     '--preset robust --motion-model window --step-penalty 0.5'),
    ('robust accepted on quality', 'robust', {'accept_on': 'quality'},
     '--preset robust --accept-on quality'),
    ('robust accepting from the first match', 'robust', {'accept_min_evidence': 0.0},
     '--preset robust --accept-min-evidence 0'),
    ('robust accepting a match that jumped', 'robust', {'accept_continuity': False},
     '--preset robust --no-accept-continuity'),
    ('robust without the hindsight discount', 'robust', {'hindsight_frames': 0},
     '--preset robust --hindsight-frames 0'),
    ('robust as before the discount (T 0.40, none)', 'robust',
     {'hindsight_frames': 0, 'confidence_temperature': 0.40},
     '--preset robust --hindsight-frames 0 --confidence-temperature 0.40'),
    ('robust + weighted fusion', 'robust', {'fusion': 'weighted'},
     '--preset robust --fusion weighted'),
]


def query_distances(ref, query, methods=ALL_METHODS) -> dict[str, np.ndarray]:
    """``(n_query, N)`` distances per method, from the matchers every engine run uses, and
    (with the sad method) the query's view changes under ``VIEW_CHANGE`` (over two frames
    under ``VIEW_CHANGE2``) and the map's local
    steps under ``MAP_STEPS`` (``core/sequence/motion.py``; an engine that does not use the view cue
    ignores them)."""
    loc = Localizer(ref, engine_config_from_preset('paper', methods=','.join(methods)),
                    load_extractor=False)
    ref.check_compatible(query.extractor, query.network or None, loc.methods,
                         query.frame_size)
    out = {m: np.stack([loc.matchers[m].distances(query.descriptors[m][i])
                        for i in range(query.n_templates)]) for m in loc.methods}
    if 'sad' in loc.methods:
        # the map's changes over every step size the default band allows (a configuration
        # without move_view_span uses the first row, the local steps)
        view = ViewChange(ref.descriptors['sad'], spans=EngineConfig().v_max)
        out[VIEW_CHANGE], out[VIEW_CHANGE2] = view.over_both(query.descriptors['sad'])
        out[MAP_STEPS] = view.map_steps
    return out


def run_engine(distances, cfg):
    """Stream precomputed distances through a fresh engine; ``(results, ms per frame)``."""
    n_frames = distances[cfg.methods[0]].shape[0]
    engine = engine_for(distances, cfg)
    t0 = time.perf_counter()
    results = [engine.step(*frame_inputs(distances, cfg.methods, i)) for i in range(n_frames)]
    return results, (time.perf_counter() - t0) * 1000.0 / max(n_frames, 1)


METRICS = ('recall_at_1', 'auc', 'max_f1', 'recall_at_100p', 'precision_at_threshold',
           'recall_at_threshold')


def _row(results: dict, label: str, s: dict, timing: dict, note: str = '') -> None:
    """Record one row's four metrics (and what else it carries) and print it."""
    results[label] = {**timing, **{k: s[k] for k in METRICS}}
    print(f'{label:45s} ' + ' / '.join('null' if s[k] is None else f'{s[k]:.2f}'
                                       for k in METRICS) + note, flush=True)


def ablation_row(distances, gt, preset: str, overrides: dict) -> tuple[dict, float]:
    """One row: the report of ``preset`` with ``overrides`` over precomputed distances, and
    its engine time (runs in this process or on a cluster worker). The engine's own decision:
    verification needs the frames' cells, which distances do not hold."""
    cfg = engine_config_from_preset(preset, **{'verify': False, **overrides})
    res, engine_ms = run_engine(distances, cfg)
    return report(res, gt, 'standard', pr_score(cfg)), engine_ms


def main(args) -> int:
    from mpf_ros.tools import speed_protocol
    from experiments.table import load_dataset
    from mpf_ros.tools.traverse import is_store
    speed_protocol.validate(args)  # refuse bad values before any work
    ref, query, gt = load_dataset(args)
    ref, query, gt = speed_protocol.apply(
        ref, query, gt, args, None if is_store(Path(args.query)) else Path(args.query))
    results, curves = {}, {}
    distances = query_distances(ref, query)
    if getattr(args, 'cluster', None):
        from mpf_ros.tools.cluster import connect, parse_cluster
        parse_cluster(args.cluster)
        with connect(args.cluster) as client:
            d, g = client.scatter([distances, gt], broadcast=True)
            futures = [client.submit(ablation_row, d, g, preset, overrides, pure=False)
                       for _, preset, overrides, _ in ROWS]
            rows = [f.result() for f in futures]  # in order, whatever order they finish in
    else:
        rows = [ablation_row(distances, gt, preset, overrides)
                for _, preset, overrides, _ in ROWS]
    for (label, preset, overrides, flags), (s, engine_ms) in zip(ROWS, rows):
        _row(results, label, s, {'flags': flags, 'engine_ms': engine_ms},
             f'   engine {engine_ms:.2f} ms')
        if label.startswith('paper'):
            curves['MPF, paper preset'] = s
        if preset == 'robust' and not overrides:
            curves['MPF, robust preset'] = s
    base = run_on_descriptors(ref, query, engine_config_from_preset('paper', methods='sad'),
                              baseline='seqslam')
    s = report(base.results, gt, 'standard')
    curves['SeqSLAM'] = s
    _row(results, 'SeqSLAM', s, {'flags': '--baseline seqslam', 'match_ms': base.match_ms})
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.plot:
        plot_pr(curves, Path(args.plot), args.title or Path(args.query).name)
    return 0


def add_arguments(p) -> None:
    from mpf_ros.tools import speed_protocol
    from experiments.table import add_arguments as table_arguments
    table_arguments(p)
    speed_protocol.add_arguments(p)
    p.add_argument('--cluster', metavar='ADDRESS|local:N',
                   help='run the rows on a Dask cluster (a scheduler address or local:N)')


if __name__ == '__main__':
    import sys

    from experiments.harness import run
    sys.exit(run('ablation', add_arguments, main,
                 'the beyond-the-paper changes alone and together on one dataset'))

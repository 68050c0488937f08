"""``python -m experiments.sweep``: every development dataset, in both directions, at every speed of
the speed and stop protocol, for one or more presets; and the leave-one-dataset-out fit of the
confidence temperature (``--calibrate``).

Each cell equals ``evaluate --reference A --query B --gt GT`` with the cell's protocol flags
(``--query-stride``, ``--reference-stride``, ``--speed-profile``): the distances of each
(direction, speed) are computed once with the same matchers and streamed through one engine
per preset. The reverse direction swaps the traverses and transposes the ground truth.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from mpf_ros.core.eval.metrics import precision_text
from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.core.sequence.engine import engine_for, frame_inputs
from mpf_ros.core.decide.confidence import posterior_confidence
from mpf_ros.core.eval.metrics import GroundTruth
from experiments.ablation import query_distances
from mpf_ros.tools.evaluate import (free_list, map_featureless, pr_score, report,
                                    results_breakdown, speed_list)

#: name -> (reference folder, query folder, ground truth), relative to --data
DATASETS = {
    'gardens_point': ('gardens_point/day_right', 'gardens_point/night_right',
                      'gardens_point/ground_truth.csv'),
    'corridor': ('corridor/ref', 'corridor/query', 'corridor/ground_truth.csv'),
    'nordland_64x32': ('nordland_64x32/summer', 'nordland_64x32/winter',
                       'nordland_64x32/ground_truth.csv'),
}

#: label -> (query stride, reference stride, speed profile); the evaluate flags of each
SPEEDS = {
    'stride 1': (1, 1, None),
    'query stride 2': (2, 1, None),
    'query stride 3': (3, 1, None),
    'reference stride 2': (1, 2, None),
    'profile mixed': (1, 1, 'mixed'),
    'profile ramp': (1, 1, 'ramp'),
    'profile stop-and-go': (1, 1, 'stop-and-go'),
    # faster than the speeds the issue names (not in the default list: --speeds picks them)
    'query stride 4': (4, 1, None),
    'query stride 5': (5, 1, None),
    # slower than the protocol's half speed: a robot at a third of the mapping speed
    'reference stride 3': (1, 3, None),
    # between two speed classes of the classes before 2026-12-21: 2/3 and 4/3 of the mapping
    # speed (classes since), 5/2 (between 2 and 3: not a class) and 7/2 (between 3 and 4: a
    # class since 2026-12-21)
    'speed 2/3': (2, 3, None),
    'speed 4/3': (4, 3, None),
    'speed 5/2': (5, 2, None),
    'speed 7/2': (7, 2, None),
}
#: the speeds a sweep runs unless --speeds names others (42 runs)
DEFAULT_SPEEDS = ('stride 1', 'query stride 2', 'query stride 3', 'reference stride 2',
                  'profile mixed', 'profile ramp', 'profile stop-and-go')

METRICS = ('recall_at_1', 'recall_at_100p', 'precision_at_threshold', 'recall_at_threshold')


def transpose(gt: GroundTruth, n_ref: int) -> GroundTruth:
    """The ground truth with the roles of reference and query swapped."""
    sets: list[set[int]] = [set() for _ in range(n_ref)]
    for q, refs in enumerate(gt.sets):
        for r in refs:
            if 0 <= r < n_ref:
                sets[r].add(q)
    return GroundTruth([frozenset(s) for s in sets])


_PAIRS: dict = {}       # (data, cache, dataset) -> (a, b, ground truth a->b), per process
_EXTRACTOR: list = []   # the feature extractor of this process, built when first needed


def _pair(data: Path, cache: Path, name: str):
    from mpf_ros.tools.traverse import extractor_config, load_or_build
    key = (str(data), str(cache), name)
    if key not in _PAIRS:
        a_dir, b_dir, gt_file = DATASETS[name]
        ecfg = extractor_config()
        a = load_or_build(data / a_dir, ecfg, None, cache, label='reference')
        b = load_or_build(data / b_dir, ecfg, None, cache, label='query')
        _PAIRS[key] = (a, b, GroundTruth.from_csv(data / gt_file, b.n_templates))
    return _PAIRS[key]


def cell_specs(args) -> list[tuple[str, str, str]]:
    """Every ``(dataset, direction, speed)`` cell of the sweep, in the order it prints."""
    return [(name, direction, speed) for name in args.datasets
            for direction in ('forward', 'reverse') for speed in args.speeds]


def cell_case(spec, data: Path, cache: Path, details: bool = False):
    """The distances and ground truth of one cell (what ``evaluate`` with the cell's flags
    computes); with ``details`` also the robot's speed per frame (times the mapping speed)
    and which frames lie at featureless places of the map (``evaluate``'s breakdown)."""
    from mpf_ros.core.describe.extractor import FeatureExtractor
    from mpf_ros.tools import speed_protocol
    from mpf_ros.tools.traverse import extractor_config
    name, direction, speed = spec
    a, b, gt_ab = _pair(Path(data), Path(cache), name)
    a_dir, b_dir, _ = DATASETS[name]
    if direction == 'forward':
        ref, query, source, gt = a, b, Path(data) / b_dir, gt_ab
    else:
        ref, query, source, gt = b, a, Path(data) / a_dir, transpose(gt_ab, a.n_templates)
    qs, rs, prof = SPEEDS[speed]
    ns = argparse.Namespace(query_stride=qs, reference_stride=rs, speed_profile=prof)
    if prof is not None and not _EXTRACTOR:
        _EXTRACTOR.append(FeatureExtractor(extractor_config()))
    schedule = speed_protocol.schedule_for(ns, query.n_templates, query)
    r2, q2, g2 = speed_protocol.apply(ref, query, gt, ns, source,
                                      extractor=_EXTRACTOR[0] if _EXTRACTOR else None,
                                      schedule=schedule)
    if not details:
        return query_distances(r2, q2), g2
    return query_distances(r2, q2), g2, schedule.speed / rs, map_featureless(r2, g2)


def run_cell(spec, data: str, cache: str, presets: list[str], calibrate: bool,
             model: dict | None = None) -> list:
    """One cell for every preset: ``[(row, (finals, correct, n_pos, continues) or None),
    ...]`` (``continues``: each final's ``MatchResult.continues``). ``model`` replaces
    options of the presets with the velocity-state model (``preset_config``).
    Runs in this process or on a cluster worker."""
    name, direction, speed = spec
    dist, gt, frame_speed, featureless = cell_case(spec, Path(data), Path(cache),
                                                   details=True)
    out = []
    for preset in presets:
        cfg = preset_config(preset, **(model or {}))
        keep = calibrate and preset == 'robust'
        results, finals, ms = run_engine(dist, cfg, keep)
        s = report(results, gt, 'standard', pr_score(cfg))
        row = {'dataset': name, 'direction': direction, 'speed': speed, 'preset': preset,
               'engine_ms': ms, 'n_queries': s['n_queries'], 'n_accepted': s['n_accepted'],
               'n_accepted_wrong': s['n_accepted_wrong'], **{k: s[k] for k in METRICS},
               'breakdown': results_breakdown(results, gt, frame_speed, featureless)}
        extra = None
        if keep:
            correct = np.array([gt.correct(i, m) for i, m, _, _ in finals])
            n_pos = sum(gt.has_match(i) for i in range(len(results)))
            cont = np.array([results[i].continues for i, _, _, _ in finals], bool)
            extra = (finals, correct, n_pos, cont)
        out.append((row, extra))
    return out


#: the velocity-state model's options a sweep may replace: (EngineConfig field, sweep flag)
MODEL_OPTIONS = (('speed_classes', '--speed-classes'), ('speed_free_min', '--speed-free-min'),
                 ('speed_free_classes', '--speed-free-classes'), ('match_on', '--match-on'))


def model_options(args) -> dict:
    """The ``MODEL_OPTIONS`` given on the command line (``None`` and empty left out)."""
    out = {}
    for field, flag in MODEL_OPTIONS:
        v = getattr(args, flag[2:].replace('-', '_'), None)
        if v is not None and (field == 'speed_free_classes' or not (
                isinstance(v, (list, tuple)) and not v)):
            out[field] = tuple(v) if isinstance(v, list) else v
    return out


def preset_config(preset: str, **model):
    """The engine configuration of ``preset``, with the velocity-state model's options
    ``model`` (``MODEL_OPTIONS``: ``speed_classes=...``, ``match_on=...``) where the preset
    has that model (the others have no classes, and their path ends where its best score
    is)."""
    cfg = engine_config_from_preset(preset)
    over = {k: v for k, v in model.items() if v is not None}
    unknown = set(over) - {f for f, _ in MODEL_OPTIONS}
    if unknown:
        raise TypeError(f'preset_config: unknown model options {sorted(unknown)}')
    if cfg.motion_model == 'speed' and over:
        cfg = engine_config_from_preset(preset, **over)
    return cfg


def run_engine(distances, cfg, keep_finals: bool = False):
    n_frames = distances[cfg.methods[0]].shape[0]
    engine = engine_for(distances, cfg)
    results, finals = [], []
    t0 = time.perf_counter()
    for i in range(n_frames):
        r = engine.step(*frame_inputs(distances, cfg.methods, i))
        results.append(r)
        # the frames that can be accepted (accept_min_evidence): what the calibration fits
        if keep_finals and r.localized and cfg.past_gate(engine.evidence_seen):
            # the stationary and hindsight discounts the engine applied to this confidence
            ev = float(engine.confidence_evidence)
            finals.append((i, r.template, ev, engine.final_scores().astype(np.float32)))
    return results, finals, (time.perf_counter() - t0) * 1000.0 / max(n_frames, 1)


def confidences(finals, radius: int, temperature: float) -> np.ndarray:
    """``confidence.posterior_confidence`` of stored final scores at another temperature."""
    return np.array([posterior_confidence(f.astype(np.float64), m, radius, temperature, ev)
                     for _, m, ev, f in finals])


def log_loss(conf: np.ndarray, correct: np.ndarray) -> float:
    c = np.clip(conf, 1e-6, 1 - 1e-6)
    return float(-np.mean(np.where(correct, np.log(c), np.log(1 - c))))


def precision_rule(rows: dict, temps: list[float], thr: float):
    """The decision-focused rule: the smallest temperature of ``temps`` at which every run in
    ``rows`` (run key -> {T: (log loss, precision, ...)}) keeps the precision of accepted
    >= ``thr``; the largest temperature when none does. A higher temperature trusts a score
    margin less, so fewer, surer matches are accepted."""
    for t in temps:
        if all(r[t][1] >= thr for r in rows.values()):
            return t
    return max(temps)


def calibrate(collected, args) -> dict:
    """Leave-one-dataset-out fit of the confidence temperature: for each dataset, the T of
    ``--temperatures`` chosen on every run of the other datasets, reported on the held-out
    one at the acceptance threshold. Two rules are printed: ``precision`` (shipped), the
    smallest T at which every training run keeps the precision of accepted >= the threshold
    (what the threshold promises, run by run); ``log-loss``, the T with the lowest mean
    log-loss of 'the match is correct' given the confidence (temperature scaling, fitted
    over all frames)."""
    temps = sorted(float(t) for t in args.temperatures.split(','))
    cfg = engine_config_from_preset('robust')
    radius, thr = cfg.confidence_radius, cfg.accept_confidence
    table = {}  # (run key) -> {T: (log loss, precision, recall, n accepted, wrong)}
    for key, (finals, correct, n_pos, cont) in collected.items():
        row = {}
        for t in temps:
            conf = confidences(finals, radius, t)
            acc = conf >= thr
            if cfg.accept_continuity:  # what accepted also needs (confidence.continues)
                acc &= cont
            ok = int((acc & correct).sum())
            row[t] = (log_loss(conf, correct), ok / acc.sum() if acc.sum() else 1.0,
                      ok / max(n_pos, 1), int(acc.sum()), int(acc.sum() - ok))
        table[key] = row
    out = {'temperatures': temps, 'rule': 'precision', 'folds': {}}
    names = sorted({k[0] for k in table})
    print(f'\nconfidence temperature, leave-one-dataset-out (radius {radius}, threshold '
          f'{thr}); rule "precision": smallest T with every training run at precision >= '
          f'{thr}; rule "log-loss": lowest mean log-loss over the training runs')
    if len(names) < 2:
        print('  leave-one-dataset-out needs at least two datasets; only the fit on all runs')
    for held in (names if len(names) >= 2 else []) + ['(all)']:
        train = {k: v for k, v in table.items() if k[0] != held}
        losses = {t: float(np.mean([r[t][0] for r in train.values()])) for t in temps}
        best_ll = min(temps, key=lambda t: losses[t])
        best = precision_rule(train, temps, thr)
        fold = {'temperature': best, 'log_loss_temperature': best_ll,
                'train_log_loss': losses,
                'train_min_precision': {t: min(r[t][1] for r in train.values()) for t in temps}}
        if held != '(all)':
            test = [k for k in table if k[0] == held]
            for rule, t_rule in (('held_out', best), ('held_out_log_loss', best_ll)):
                fold[rule] = {f'{k[1]} / {k[2]}': dict(zip(
                    ('log_loss', 'precision', 'recall', 'n_accepted', 'wrong'), table[k][t_rule]))
                    for k in test}
            msg = []
            for rule, t_rule in (('precision', best), ('log-loss', best_ll)):
                ps = [table[k][t_rule][1] for k in test]
                rs = [table[k][t_rule][2] for k in test]
                below = sum(p < thr for p in ps)
                msg.append(f'{rule} T = {t_rule:.2f}: held-out precision min {min(ps):.3f} '
                           f'({below} of {len(ps)} runs below {thr}), recall mean '
                           f'{np.mean(rs):.2f}')
            print(f'  held out {held:15s} ' + '; '.join(msg))
        else:
            print(f'  all runs               precision T = {best:.2f}; log-loss T = '
                  f'{best_ll:.2f}')
        out['folds'][held] = fold
    return out


def main(args) -> int:
    from mpf_ros.core.errors import MPFError
    for kind, given, known in (('--datasets', args.datasets, DATASETS),
                               ('--speeds', args.speeds, SPEEDS)):
        bad = [g for g in given if g not in known]
        if bad:
            raise MPFError(f'{kind}: unknown {bad}; expected a subset of {list(known)}')
    presets = args.presets.split(',')
    for p in presets:  # refuse an unknown preset or bad classes before any work
        preset_config(p, **model_options(args))
    rows, collected = [], {}
    print('| dataset | direction | speed | preset | R@1 | R@100%P | P accepted | R accepted | '
          'accepted (wrong) | engine ms |')
    print('|---|---|---|---|---|---|---|---|---|---|')
    specs = cell_specs(args)
    common = (str(args.data), str(args.cache), presets, bool(args.calibrate),
              model_options(args))

    def show(cell) -> None:
        for row, extra in cell:
            rows.append(row)
            print(f'| {row["dataset"]} | {row["direction"]} | {row["speed"]} | {row["preset"]} '
                  f'| {row["recall_at_1"]:.2f} | {row["recall_at_100p"]:.2f} | '
                  f'{precision_text(row["precision_at_threshold"], row["n_accepted"])} | '
                  f'{row["recall_at_threshold"]:.2f} | '
                  f'{row["n_accepted"]} ({row["n_accepted_wrong"]}) | {row["engine_ms"]:.2f} |',
                  flush=True)
            if extra is not None:
                collected[(row['dataset'], row['direction'], row['speed'])] = extra

    if getattr(args, 'cluster', None):
        from mpf_ros.tools.cluster import connect, parse_cluster
        parse_cluster(args.cluster)
        # the workers read --data and --cache at these paths (a shared file system)
        with connect(args.cluster) as client:
            futures = client.map(run_cell, specs, *[[c] * len(specs) for c in common],
                                 pure=False)
            for f in futures:  # in order, whatever order they finish in
                show(f.result())
    else:
        for spec in specs:
            show(run_cell(spec, *common))
    out = {'rows': rows}
    pooled = pooled_breakdown(rows)
    if pooled:
        print(pooled_table(pooled))
        out['pooled_breakdown'] = pooled
    if args.calibrate:
        out['calibration'] = calibrate(collected, args)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


#: the groups of ``speeds.breakdown`` that ``pooled_breakdown`` sums over the cells
POOLED_GROUPS = ('0-2 frames since a speed change, textured place',
                 '3-7 frames since a speed change, textured place',
                 '8+ frames since a speed change, textured place', 'featureless place',
                 'textured place')


def pooled_breakdown(rows: list[dict]) -> list[dict]:
    """The breakdown rows of every cell summed per (preset, dataset, kind of run, group):
    the runs at one constant speed (strides) and the runs whose speed changes (profiles)
    apart, so that what a speed change costs and what featureless places cost can be read
    beside each other."""
    sums: dict[tuple, list[int]] = {}
    for row in rows:
        kind = 'profiles' if row['speed'].startswith('profile') else 'constant speed'
        for b in row.get('breakdown', ()):
            if b['group'] not in POOLED_GROUPS:
                continue
            key = (row['preset'], row['dataset'], kind, b['group'])
            acc = sums.setdefault(key, [0, 0, 0, 0, 0])
            acc[0] += b['n_frames']
            acc[1] += b['n_with_match']
            acc[2] += b['n_correct']
            acc[3] += b['n_accepted']
            acc[4] += b['n_accepted_wrong']
    return [{'preset': k[0], 'dataset': k[1], 'runs': k[2], 'group': k[3], 'n_frames': v[0],
             'n_with_match': v[1], 'n_correct': v[2],
             'recall_at_1': v[2] / v[1] if v[1] else None,
             'n_accepted': v[3], 'n_accepted_wrong': v[4]} for k, v in sums.items()]


def pooled_table(pooled: list[dict]) -> str:
    lines = ['', 'R@1 and accepted (wrong) by group of frames, pooled over each dataset\'s runs '
             '(both directions):', '| preset | dataset | runs | frames | number | R@1 | accepted '
             '(wrong) |', '|---|---|---|---|---|---|---|']
    for p in pooled:
        r1 = '-' if p['recall_at_1'] is None else f"{p['recall_at_1']:.3f}"
        lines.append(f"| {p['preset']} | {p['dataset']} | {p['runs']} | {p['group']} | "
                     f"{p['n_frames']} | {r1} | {p['n_accepted']} ({p['n_accepted_wrong']}) |")
    return '\n'.join(lines)


def add_arguments(p) -> None:
    p.add_argument('--data', default='../shared/data', help='folder holding the datasets')
    p.add_argument('--datasets', type=lambda s: s.split(','), default=list(DATASETS),
                   help=f'comma separated subset of {",".join(DATASETS)}')
    p.add_argument('--speeds', type=lambda s: s.split(','), default=list(DEFAULT_SPEEDS),
                   help=f'comma separated subset of: {", ".join(SPEEDS)}')
    p.add_argument('--presets', default='robust', help='comma separated presets')
    p.add_argument('--calibrate', action='store_true', help='leave-one-dataset-out fit of '
                   'the confidence temperature of the robust preset (the smallest T at which '
                   'every training run keeps precision of accepted >= the threshold; the '
                   'log-loss fit printed beside it)')
    p.add_argument('--temperatures', default='0.2,0.25,0.3,0.35,0.4,0.45,0.5,0.6',
                   help='candidate temperatures for --calibrate')
    p.add_argument('--speed-classes', type=speed_list, metavar='V,V,...',
                   help='speed classes of the velocity-state model (robust preset), templates '
                   'per frame, comma separated; fractions such as 1/3 are read as such '
                   '(default: the preset\'s)')
    p.add_argument('--speed-free-min', type=float, metavar='V',
                   help='robust preset: moving classes slower than V are entered only from '
                   'their neighbouring classes (default: the preset\'s)')
    p.add_argument('--speed-free-classes', type=free_list, metavar='V,V,...|all',
                   help='robust preset: the classes entered from any class at once; the others '
                   "only from their neighbours; 'all': every class up to 3x (default: the "
                   "preset's)")
    p.add_argument('--match-on', choices=['path', 'window', 'window-at-stop'],
                   help="robust preset: which template is reported (evaluate --match-on; "
                   "default: the preset's, path)")
    p.add_argument('--cache', default='.mpf_cache', help='descriptor cache folder')
    p.add_argument('--cluster', metavar='ADDRESS|local:N',
                   help='run the cells on a Dask cluster (a scheduler address or local:N); '
                   'the workers must read --data and --cache at the same paths')
    p.add_argument('--json', type=Path)


if __name__ == '__main__':
    import sys

    from experiments.harness import run
    sys.exit(run('sweep', add_arguments, main,
                 ('every dataset, both directions, every speed of the speed protocol; --calibrate '
                  'fits the confidence temperature (leave-one-dataset-out)')))

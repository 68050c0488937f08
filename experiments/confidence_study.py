"""Does a confidence that calibrates itself on the route transfer better than the fitted one?

Reads the per-frame evidence of ``experiments.confidence_features`` (the robust preset over
every run of the trust protocol) and scores candidate acceptance statistics, each one
number a frame, higher = surer:

- ``posterior``: today's confidence (posterior mass within +-R at the fitted temperature
  0.30, the hindsight and stationary discounts applied; as the engine computed it), at
  today's threshold .99 and at a threshold chosen leave-one-dataset-out;
- ``margin``: the best path's lead over the best path ending outside +-R (discounted);
- ``z``: that lead in units of the spread of every wrong template's score in the same frame
  (the frame's own rejected candidates as the null; assumes the wrong templates' scores are
  alike in spread across routes);
- ``tail``: the lead in units of the spacing of the best wrong candidates' scores (local
  maxima at least ``NMS`` templates apart: an exponential tail fitted to the frame's own
  near-misses; assumes the best wrong score is the top of such a tail);
- ``route``: the lead against the route's own leads so far (its median over the frames
  before; assumes most of a route's frames are placed right: it does not hold on an aliased
  route, which is what the protocol checks).

Every statistic keeps the engine's gates (evidence seen, continuity) and verification's
acceptances (a verified frame is accepted whatever the statistic). Its threshold is chosen
leave-one-dataset-out: the least that keeps the precision of the engine's own acceptances
>= .99 on every run of the two training datasets; the held-out dataset's runs are then
reported with verification's acceptances added.

    python -m experiments.confidence_study --features /tmp/conf/base
        [--out results/confidence/study.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments.trust_protocol import ROOT, provenance

T_FITTED, ACCEPT = 0.30, 0.99
NMS, TAIL = 5, 10  # near-miss peaks at least NMS templates apart; TAIL of them fit the tail
TARGET = 0.99


def load(folder: Path) -> list[dict]:
    runs = []
    for f in sorted(folder.glob('*.npz')):
        z = np.load(f, allow_pickle=False)
        run = {k: z[k] for k in z.files if k != 'meta'}
        run.update(json.loads(str(z['meta'])))
        run['name'] = f.stem
        runs.append(run)
    return runs


def posterior(run: dict, temperature: float) -> np.ndarray:
    """Today's confidence recomputed from the stored differences (the templates beyond the
    K kept ones counted at the K-th difference: an upper bound on their mass)."""
    e = run['evid'][:, None].astype(np.float64)
    d_in = run['d_in'].astype(np.float64)
    d_out = run['d_out'].astype(np.float64)
    inside = np.where(np.isfinite(d_in), np.exp(-e * np.where(np.isfinite(d_in), d_in, 0)
                                                / temperature), 0.0).sum(1)
    fin = np.isfinite(d_out)
    outside = np.where(fin, np.exp(-e * np.where(fin, d_out, 0) / temperature), 0.0).sum(1)
    kept = fin.sum(1)
    last = np.where(kept > 0, d_out[np.arange(len(d_out)), np.maximum(kept - 1, 0)], np.inf)
    rest = np.maximum(run['n_out'] - kept, 0)
    outside += rest * np.exp(-e[:, 0] * np.where(np.isfinite(last), last, 0) / temperature) \
        * (rest > 0)
    with np.errstate(invalid='ignore', divide='ignore'):
        return np.where(run['loc'], np.minimum(1.0, inside / (inside + outside)), 0.0)


def lead(run: dict) -> np.ndarray:
    """The discounted lead of the match over the best template outside +-R."""
    d = run['d_out'][:, 0].astype(np.float64)
    return np.where(run['loc'] & np.isfinite(d), run['evid'] * d, 0.0)


def tail_spacing(run: dict) -> np.ndarray:
    """Mean spacing of the best TAIL near-miss peaks (local maxima NMS apart) below the best."""
    out = np.full(len(run['loc']), np.nan)
    for i in np.flatnonzero(run['loc']):
        d, off = run['d_out'][i], run['off_out'][i]
        peaks: list[float] = []
        seen: list[int] = []
        for dj, oj in zip(d, off):
            if not np.isfinite(dj):
                break
            if all(abs(int(oj) - s) >= NMS for s in seen):
                seen.append(int(oj))
                peaks.append(float(dj))
                if len(peaks) > TAIL:
                    break
        if len(peaks) > 1:
            out[i] = np.mean(np.diff(peaks))
    return out


def statistics(run: dict) -> dict[str, np.ndarray]:
    m = lead(run)
    e = run['evid'].astype(np.float64)
    with np.errstate(invalid='ignore', divide='ignore'):
        z = m / run['std_out']
        tail = m / (e * tail_spacing(run))
        past = np.full(len(m), np.nan)
        seen: list[float] = []
        for i in range(len(m)):
            if len(seen) >= 10:
                past[i] = np.median(seen)
            if run['loc'][i] and run['gate'][i]:
                seen.append(m[i])
        route = m / past
    clean = lambda x: np.where(np.isfinite(x) & run['loc'], x, -np.inf)  # noqa: E731
    conf = np.where(run['loc'], np.nan_to_num(run['conf'].astype(np.float64)), 0.0)
    return {'posterior': conf, 'margin': clean(m), 'z': clean(z),
            'tail': clean(tail), 'route': clean(route)}


def figures(run: dict, score: np.ndarray, threshold: float, verified: bool = True) -> dict:
    """Precision and recall of ``accepted``: the statistic's acceptances behind the engine's
    gates, or verified (``verified``: the engine's alone, without verification)."""
    eng = run['loc'] & run['gate'] & run['cont'] & (score >= threshold)
    acc = eng | run['ver'] if verified else eng
    ok = np.where(eng, run['eng_ok'], run['fin_ok']) & acc
    n_match = max(int(run['has_match'].sum()), 1)
    return {'precision': float(ok.sum() / acc.sum()) if acc.sum() else 1.0,
            'recall': float(ok.sum() / n_match), 'n_accepted': int(acc.sum()),
            'n_wrong': int((acc & ~ok).sum())}


def choose(runs: list[dict], scores: list[np.ndarray]) -> float:
    """The least threshold that keeps the precision of the engine's own acceptances (without
    verification's, which the statistic cannot change) >= TARGET on every run given."""
    cands = np.unique(np.concatenate([s[np.isfinite(s)] for s in scores]))
    best = np.inf  # precision is not monotone: scan down from the top to the first failure
    for t in cands[::-1][:: max(1, len(cands) // 4000)]:
        if all(figures(r, s, t, False)['precision'] >= TARGET for r, s in zip(runs, scores)):
            best = t
        else:
            break
    return float(best)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.confidence_study')
    p.add_argument('--features', type=Path, required=True)
    p.add_argument('--out', type=Path, default=ROOT / 'results' / 'confidence' / 'study.json')
    p.add_argument('--engine-only', action='store_true',
                   help="report the engine's own acceptances (without verification's)")
    a = p.parse_args(argv)
    with_verified = not a.engine_only
    runs = load(a.features)
    stats = [statistics(r) for r in runs]
    for r in runs[:4]:  # the stored differences reproduce the engine's confidence
        agree = np.mean(np.abs(posterior(r, T_FITTED) - np.where(
            r['loc'], np.nan_to_num(r['conf']), 0.0)) < 1e-3)
        print(f'{r["name"]}: recomputed confidence agrees on {agree:.3f} of frames')
    datasets = sorted({r['dataset'] for r in runs})
    rows, summary = [], {}
    for name in stats[0]:
        rules = [(name, 'loo')] + ([(name, 'fixed')] if name == 'posterior' else [])
        for stat, how in rules:
            label = f'{stat} ({"threshold .99" if how == "fixed" else "leave-one-out"})'
            summary[label] = {}
            for held in datasets:
                train = [(r, s[stat]) for r, s in zip(runs, stats) if r['dataset'] != held]
                t = ACCEPT if how == 'fixed' else choose([r for r, _ in train],
                                                         [s for _, s in train])
                test = [(r, s[stat]) for r, s in zip(runs, stats) if r['dataset'] == held]
                figs = []
                for r, s in test:
                    f = figures(r, s, t, with_verified)
                    figs.append(f)
                    rows.append({'rule': label, 'held_out': held, 'threshold': t,
                                 'run': r['name'], 'shift': r['shift'], 'stride': r['stride'],
                                 'direction': r['direction'], **f})
                summary[label][held] = {
                    'threshold': t, 'min_precision': min(f['precision'] for f in figs),
                    'runs_below': sum(f['precision'] < TARGET for f in figs),
                    'mean_recall': float(np.mean([f['recall'] for f in figs])),
                    'min_recall_unshifted_q1': min(
                        f['recall'] for f, (r, _) in zip(figs, test)
                        if r['shift'] == 0 and r['stride'] == 1)}
    lines = ['| rule | ' + ' | '.join(datasets) + ' |', '|---|' + '---|' * len(datasets)]
    for label, per in summary.items():
        cells = [f"{v['runs_below']} below / P {v['min_precision']:.3f} / R "
                 f"{v['mean_recall']:.3f} (min q1 {v['min_recall_unshifted_q1']:.3f}) "
                 f"@ {v['threshold']:.3g}" for v in (per[d] for d in datasets)]
        lines.append(f'| {label} | ' + ' | '.join(cells) + ' |')
    table = '\n'.join(lines)
    print(table)
    out = {**provenance(argv, 'confidence_study'),
           'features': 'python -m experiments.confidence_features --out '
           + str(a.features), 'summary': summary, 'rows': rows, 'table': table}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())

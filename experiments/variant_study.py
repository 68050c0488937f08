"""Variants of the robust preset side by side, and a leave-one-dataset-out choice among them.

Each variant is a folder of ``experiments.confidence_features`` dumps (the same runs with
one or more engine settings changed, ``--set``). For every run it computes the product's
figures from the stored frames: R@1 of the reported (verified) match, and the precision and
recall of ``accepted``. Then, for each held-out dataset, it picks the variant with the best
mean recall of ``accepted`` on the two others among those whose precision is >= .99 on every
one of their runs (speed profiles included), and reports the held-out dataset's runs with it.

    python -m experiments.variant_study --variant base=/tmp/conf/base
        --variant stiff2=/tmp/conf/stiff_2 [...] --out results/motion/stiffness.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments.trust_protocol import ROOT, provenance

TARGET = 0.99


def run_figures(path: Path, engine_only: bool = False) -> dict:
    """One run's figures; ``engine_only``: the engine's own matches and acceptances, as if
    verification were off (a variant of the engine judged apart from verification)."""
    z = np.load(path, allow_pickle=False)
    meta = json.loads(str(z['meta']))
    has, ok, acc = z['has_match'], z['fin_ok'], z['fin_acc']
    if engine_only:
        ok, acc = z['eng_ok'] & z['loc'], z['eng_acc']
    n = max(int(has.sum()), 1)
    good = acc & ok
    eng = z['eng_acc']
    return {'run': path.stem, 'dataset': meta['dataset'], 'direction': meta['direction'],
            'shift': meta['shift'], 'stride': meta['stride'],
            'profile': meta.get('profile', ''),
            'recall_at_1': float((ok & has).sum() / n),
            'precision': float(good.sum() / acc.sum()) if acc.sum() else 1.0,
            'recall': float(good.sum() / n), 'n_accepted': int(acc.sum()),
            'n_wrong': int((acc & ~ok).sum()),
            'engine_precision': float((eng & z['eng_ok']).sum() / eng.sum())
            if eng.sum() else 1.0,
            'engine_recall': float((eng & z['eng_ok']).sum() / n)}


def summarise(rows: list[dict]) -> dict:
    const = [r for r in rows if not r['profile']]
    q1 = [r for r in const if r['stride'] == 1]
    return {'runs': len(rows), 'runs_below': sum(r['precision'] < TARGET for r in rows),
            'min_precision': min(r['precision'] for r in rows),
            'mean_recall': float(np.mean([r['recall'] for r in const])),
            'min_recall_unshifted_q1': min(r['recall'] for r in q1 if r['shift'] == 0),
            'min_recall_shifted': min((r['recall'] for r in const if r['shift'] != 0),
                                      default=float('nan')),
            'mean_recall_at_1_q1': float(np.mean([r['recall_at_1'] for r in q1])),
            'mean_recall_profiles': float(np.mean([r['recall'] for r in rows
                                                   if r['profile']]))
            if any(r['profile'] for r in rows) else float('nan')}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.variant_study')
    p.add_argument('--variant', action='append', required=True, metavar='NAME=FOLDER')
    p.add_argument('--out', type=Path, required=True)
    p.add_argument('--engine-only', action='store_true',
                   help="score the engine's own matches and acceptances (verification apart)")
    a = p.parse_args(argv)
    variants = dict(v.split('=', 1) for v in a.variant)
    rows = {name: [run_figures(f, a.engine_only) for f in sorted(Path(folder).glob('*.npz'))]
            for name, folder in variants.items()}
    common = set.intersection(*({r['run'] for r in rs} for rs in rows.values()))
    rows = {k: [r for r in rs if r['run'] in common] for k, rs in rows.items()}
    datasets = sorted({r['dataset'] for rs in rows.values() for r in rs})
    per = {k: {d: summarise([r for r in rs if r['dataset'] == d]) for d in datasets}
           for k, rs in rows.items()}
    choice = {}
    for held in datasets:
        train = [d for d in datasets if d != held]
        ok = [k for k in variants if all(per[k][d]['runs_below'] == 0 for d in train)]
        best = max(ok, key=lambda k: np.mean([per[k][d]['mean_recall'] for d in train]),
                   default=None)
        choice[held] = {'chosen': best, 'trained_on': train, 'eligible': ok,
                        'held_out': per[best][held] if best else None}
    lines = ['| variant | ' + ' | '.join(datasets) + ' |', '|---|' + '---|' * len(datasets)]
    for k in variants:
        cells = [f"{s['runs_below']}/{s['runs']} below .99 (min P {s['min_precision']:.3f}); "
                 f"R mean {s['mean_recall']:.3f}, min q1 {s['min_recall_unshifted_q1']:.3f}, "
                 f"min shifted {s['min_recall_shifted']:.3f}, profiles "
                 f"{s['mean_recall_profiles']:.3f}; R@1 q1 {s['mean_recall_at_1_q1']:.3f}"
                 for s in (per[k][d] for d in datasets)]
        lines.append(f'| {k} | ' + ' | '.join(cells) + ' |')
    lines.append('')
    for held, c in choice.items():
        lines.append(f"held out {held}: chosen {c['chosen']} (eligible on "
                     f"{', '.join(c['trained_on'])}: {', '.join(c['eligible']) or 'none'})")
    table = '\n'.join(lines)
    print(table)
    out = {**provenance(argv, 'variant_study'), 'variants': variants, 'summary': per,
           'choice': choice, 'rows': rows, 'table': table}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())

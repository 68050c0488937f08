"""The study that chose verification's decision constants, as one command.

Inputs: the per-frame features of ``experiments/verification_features.py`` (one .npz per
evaluate run of the robust preset, unverified, with each match's path), for Gardens Point
and the Corridor, both directions, shifts 0 / +-0.15, strides 1 and 2. For each decoy
quantile and margin it replays the decision (``verification_rules.evaluate``, the rule the
product's ``core/verify.Verifier`` implements) and reports per dataset the runs whose
precision of accepted falls below .99, the wrong acceptances and the mean recall. A value
is chosen leave-one-dataset-out: the smallest margin (at the chosen quantile) that keeps
every run of the training dataset at >= .99.

    python -m experiments.verification_study --features DIR [--out results/verification/study.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments.trust_protocol import ROOT, provenance
from experiments.verification_rules import evaluate, load


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.verification_study')
    p.add_argument('--features', type=Path, required=True)
    p.add_argument('--out', type=Path, default=ROOT / 'results' / 'verification' / 'study.json')
    a = p.parse_args(argv)
    data = {f.stem: load(f) for f in sorted(a.features.glob('*_robust.npz'))}
    rows = []
    for q in (1.0, 0.99, 0.95, 0.9):
        for margin in (1.5, 2.0, 2.5, 3.0):
            row = {'decoy_quantile': q, 'margin': margin, 'peak': 1.1, 'peak_radius': 2}
            for ds in ('gardens_point', 'corridor'):
                es = {k: evaluate(d, 'hybrid', q, margin, 0.0, rho=1.1, r=2, keep_engine=True)
                      for k, d in data.items() if k.startswith(ds)}
                base = {k: evaluate(d, 'engine') for k, d in data.items() if k.startswith(ds)}
                row[ds] = {
                    'runs': len(es), 'runs_below_099': int(sum(e['prec'] < .99 for e in es.values())),
                    'min_precision': float(min(e['prec'] for e in es.values())),
                    'wrong': int(sum(e['wrong'] for e in es.values())),
                    'mean_recall': float(np.mean([e['rec'] for e in es.values()])),
                    'mean_recall_unverified': float(np.mean([e['rec'] for e in base.values()])),
                    'mean_r1': float(np.mean([e['r1'] for e in es.values()]))}
            rows.append(row)
            print(json.dumps(row))
    chosen = {}
    for held in ('gardens_point', 'corridor'):
        train = 'corridor' if held == 'gardens_point' else 'gardens_point'
        ok = [r for r in rows if r['decoy_quantile'] == 0.99 and r[train]['runs_below_099'] == 0]
        best = min(ok, key=lambda r: r['margin'])
        chosen[held] = {'trained_on': train, 'margin': best['margin'], 'held_out': best[held]}
    out = {**provenance(argv, 'verification_study'), 'inputs': str(a.features), 'rows': rows,
           'leave_one_dataset_out': chosen}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))
    print(json.dumps(chosen, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())

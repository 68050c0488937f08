"""Can a map without stamps or poses tell a hole from a turn by appearance alone?

For every development traverse: the step between neighbouring templates (SAD: mean absolute
difference of the 64x32 patch-normalised images; CNN and HOG: cosine distance), as a
multiple of the traverse's median step, against the step across a stretch of 5 .. 40
templates taken out. A boundary found by appearance would need the steps across holes to lie
beyond every step between neighbours; they do not (the largest neighbour steps are as large
as the typical step across 40 missing templates), so ``build-map`` starts no segment on
appearance. Writes JSON with its provenance.

    python -m experiments.appearance_steps [--out results/faults/appearance_steps.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mpf_ros.tools.provenance import provenance
from mpf_ros.tools.traverse import extractor_config, load_or_build

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / 'shared' / 'data'
TRAVERSES = {'gardens_point': ('day_right', 'night_right'), 'corridor': ('ref', 'query'),
             'nordland_64x32': ('summer', 'winter')}
HOLES = (5, 10, 20, 40)


def steps(x: np.ndarray, gap: int, method: str) -> np.ndarray:
    if method == 'sad':
        return np.abs(x[gap:] - x[:-gap]).mean(axis=1)
    u = x / np.linalg.norm(x, axis=1, keepdims=True)
    return 1.0 - (u[gap:] * u[:-gap]).sum(axis=1)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.appearance_steps')
    p.add_argument('--cache', type=Path, default=ROOT / '.mpf_cache')
    p.add_argument('--out', type=Path, default=None)
    a = p.parse_args(argv)
    ecfg = extractor_config(('sad', 'hog', 'cnn', 'cnnd'))
    rows = []
    for ds, sides in TRAVERSES.items():
        for side in sides:
            s = load_or_build(DATA / ds / side, ecfg, None, a.cache, None, 'traverse')
            for m in ('sad', 'hog', 'cnn'):
                x = np.asarray(s.descriptors[m], np.float64).reshape(s.n_templates, -1)
                one = steps(x, 1, m)
                med = float(np.median(one))
                row = {'traverse': f'{ds}/{side}', 'method': m,
                       'neighbour_step_max': round(float(one.max()) / med, 2),
                       'neighbour_step_p99': round(float(np.percentile(one, 99)) / med, 2)}
                for h in HOLES:
                    across = steps(x, h + 1, m) / med
                    row[f'hole_{h}_median'] = round(float(np.median(across)), 2)
                    # the share of such holes a threshold at the largest neighbour step finds
                    row[f'hole_{h}_found'] = round(float(np.mean(across > one.max() / med)), 3)
                rows.append(row)
                print(row, flush=True)
    lines = ['| traverse | method | largest step between neighbours (x median) | step across '
             + ' / '.join(f'{h}' for h in HOLES) + ' missing (median) | share of such holes '
             'beyond the largest neighbour step |', '|---|---|---|---|---|']
    for r in rows:
        lines.append(f"| {r['traverse']} | {r['method']} | {r['neighbour_step_max']:.2f} | "
                     + ' / '.join(f"{r[f'hole_{h}_median']:.2f}" for h in HOLES) + ' | '
                     + ' / '.join(f"{r[f'hole_{h}_found']:.2f}" for h in HOLES) + ' |')
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({**provenance('python -m experiments.appearance_steps '
                                                  + ' '.join(argv)), 'rows': rows,
                                     'table': '\n'.join(lines)}, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())

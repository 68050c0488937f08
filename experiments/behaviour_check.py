"""Does a change keep the product's figures? Runs ``evaluate`` with every preset on every
development dataset, both directions, stride 1, and writes each run's JSON into a folder;
``--compare`` then holds two such folders side by side, key by key and frame by frame.

    python -m experiments.behaviour_check --out /tmp/before        # on the old commit
    python -m experiments.behaviour_check --out /tmp/after         # on the new one
    python -m experiments.behaviour_check --compare /tmp/before /tmp/after [--tol 1e-9]

The comparison passes only when every run exists in both folders, every figure evaluate
reports is equal within ``--tol``, and every frame has the same template, the same
``accepted`` and the same confidence within ``--tol``. It prints what differs and exits 1 if
anything does.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / 'shared' / 'data'
PAIRS = {'gardens_point': ('day_right', 'night_right'), 'corridor': ('ref', 'query'),
         'nordland_64x32': ('summer', 'winter')}
PRESETS = ('paper', 'robust', 'robust-window')
FIGURES = ('recall_at_1', 'auc', 'max_f1', 'recall_at_100p', 'n_queries', 'query_stride',
           'precision_at_threshold', 'recall_at_threshold', 'n_accepted')


def run_all(out: Path, datasets: list[str], presets: list[str], timeout: float,
            extra: list[str] = ()) -> None:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    for ds in datasets:
        for direction in ('fwd', 'rev'):
            a, b = PAIRS[ds]
            ref, query = (a, b) if direction == 'fwd' else (b, a)
            for preset in presets:
                path = out / f'{ds}_{direction}_{preset}.json'
                cmd = [sys.executable, '-m', 'mpf_ros', 'evaluate',
                       '--reference', str(DATA / ds / ref), '--query', str(DATA / ds / query),
                       '--gt', str(DATA / ds / 'ground_truth.csv'), '--preset', preset,
                       '--cache', str(ROOT / '.mpf_cache'), '--json', str(path), *extra]
                subprocess.run(cmd, cwd=ROOT, check=True, timeout=timeout,
                               capture_output=True)
                d = json.loads(path.read_text())
                print(f"{path.name}: R@1 {d['recall_at_1']:.4f} accepted "
                      f"{d.get('n_accepted', '-')} ({time.time() - t0:.0f} s)", flush=True)


def close(x, y, tol: float) -> bool:
    """Two reported values (a number, or None where the frame had no match) agree."""
    if x is None or y is None:
        return x is y
    return abs(float(x) - float(y)) <= tol


def compare(a: Path, b: Path, tol: float) -> list[str]:
    problems = []
    names = sorted({p.name for p in a.glob('*.json')} | {p.name for p in b.glob('*.json')})
    for name in names:
        if not (a / name).exists() or not (b / name).exists():
            problems.append(f'{name}: only in {a if (a / name).exists() else b}')
            continue
        x, y = json.loads((a / name).read_text()), json.loads((b / name).read_text())
        for key in FIGURES:
            if (key in x) != (key in y):
                problems.append(f'{name}: {key} only on one side')
            elif key in x and abs(float(x[key]) - float(y[key])) > tol:
                problems.append(f'{name}: {key} {x[key]} -> {y[key]}')
        mx, my = x['matches'], y['matches']
        if len(mx) != len(my):
            problems.append(f'{name}: {len(mx)} matches -> {len(my)}')
            continue
        for p, q in zip(mx, my):
            if (p['frame'], p['template'], p['accepted']) != \
                    (q['frame'], q['template'], q['accepted']) or \
                    not close(p['confidence'], q['confidence'], tol) or \
                    not close(p['quality'], q['quality'], tol):
                problems.append(f"{name}: frame {p['frame']}: template {p['template']} -> "
                                f"{q['template']}, accepted {p['accepted']} -> {q['accepted']}"
                                f", confidence {p['confidence']} -> {q['confidence']}, "
                                f"quality {p['quality']} -> {q['quality']}")
    if not names:
        problems.append(f'no runs in {a} or {b}')
    return problems


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog='python -m experiments.behaviour_check',
                                description=__doc__.split('\n\n')[0])
    p.add_argument('--out', type=Path, help='folder for this commit\'s runs')
    p.add_argument('--compare', nargs=2, type=Path, metavar=('BEFORE', 'AFTER'))
    p.add_argument('--tol', type=float, default=0.0,
                   help='largest difference allowed in a figure or a confidence (default 0: '
                        'bit for bit as JSON writes it)')
    p.add_argument('--datasets', default=','.join(PAIRS))
    p.add_argument('--presets', default=','.join(PRESETS))
    p.add_argument('--timeout', type=float, default=1800.0, help='seconds per run')
    p.add_argument('--cnn-backend', help="evaluate's --cnn-backend (what the matchers' products "
                   'run on; the cached descriptors are the same)')
    a = p.parse_args(argv)
    if a.compare:
        problems = compare(*a.compare, a.tol)
        for line in problems:
            print(line)
        n = len(list(a.compare[0].glob('*.json')))
        print(f'{n} runs compared: ' + ('identical' if not problems else
                                        f'{len(problems)} differences'))
        return 1 if problems else 0
    if not a.out:
        p.error('give --out FOLDER to run, or --compare BEFORE AFTER')
    run_all(a.out, a.datasets.split(','), a.presets.split(','), a.timeout,
            ['--cnn-backend', a.cnn_backend] if a.cnn_backend else [])
    return 0


if __name__ == '__main__':
    sys.exit(main())

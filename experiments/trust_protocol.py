"""The in-sample protocol of the robust preset's decision, as one command: the preset
and its constants were chosen on these same datasets, so its figures are in-sample (the
leave-one-dataset-out figures come from the studies that chose each value).

Every development dataset of ../shared/data, both directions, stride 1 and query stride 2,
without and with the synthetic viewpoint shift of +-0.15: the robust preset (its figures
with and without verification, from the same run) and robust-window at stride 1 beside it.
Writes one JSON with the command, commit, date and machine, every run's figures, and a
Markdown table.

    python -m experiments.trust_protocol [--datasets ...] [--shifts 0,0.15,-0.15]
        [--strides 1,2] [--profiles mixed,ramp,stop-and-go] [--out results/trust/protocol.json]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from mpf_ros.core.eval.metrics import precision_text
from mpf_ros.tools.provenance import provenance as made_by

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / 'shared' / 'data'
PAIRS = {'gardens_point': ('day_right', 'night_right'), 'corridor': ('ref', 'query'),
         'nordland_64x32': ('summer', 'winter')}
KEYS = ('recall_at_1', 'recall_at_100p', 'precision_at_threshold', 'recall_at_threshold',
        'n_accepted', 'n_accepted_wrong', 'n_queries', 'interval_level', 'interval_coverage',
        'n_intervals', 'interval_median_width')


def provenance(argv, name: str = 'trust_protocol') -> dict:
    """Command, commit (and whether the tree was dirty), date and machine of a run of
    ``python -m experiments.<name>`` with ``argv``."""
    return made_by(f'python -m experiments.{name} ' + ' '.join(argv))


def run(ds: str, direction: str, shift: float, stride: int, preset: str, out: Path,
        timeout: float, profile: str = '') -> dict:
    a, b = PAIRS[ds]
    ref, query = (a, b) if direction == 'fwd' else (b, a)
    cmd = [sys.executable, '-m', 'mpf_ros', 'evaluate', '--reference', str(DATA / ds / ref),
           '--query', str(DATA / ds / query), '--gt', str(DATA / ds / 'ground_truth.csv'),
           '--preset', preset, '--methods', 'sad,hog,cnn,cnnd', '--fusion', 'mpf',
           '--cache', str(ROOT / '.mpf_cache'), '--query-stride', str(stride),
           '--json', str(out)]
    if shift:
        cmd += ['--query-viewpoint-shift', str(shift)]
    if profile:
        cmd += ['--speed-profile', profile]
    subprocess.run(cmd, cwd=ROOT, check=True, timeout=timeout, capture_output=True)
    d = json.loads(out.read_text())
    row = {'dataset': ds, 'direction': f'{ref} -> {query}', 'shift': shift, 'stride': stride,
           'profile': profile, 'preset': preset, **{k: d.get(k) for k in KEYS}}
    row['share_accepted'] = d['n_accepted'] / max(d['n_queries'], 1)
    if 'unverified' in d:
        row['unverified'] = {k: d['unverified'][k] for k in KEYS if k in d['unverified']}
        row['unverified']['share_accepted'] = d['unverified']['n_accepted'] / \
            max(d['n_queries'], 1)
        row['n_verified'] = d['n_verified']
        row['verify_ms_per_frame'] = d['verify_ms_per_frame']
    return row


def coverage_text(r: dict) -> str:
    """The share of a run's intervals that held the true place, with the level they claim."""
    c = r.get('interval_coverage')
    if c is None:
        return '-'
    return f"{c:.3f} ({r['interval_level']:.2f})"


def table(rows: list[dict]) -> str:
    head = ('| dataset | direction | shift | stride or profile | R@1 | R@100P | share accepted | '
            'precision | recall | interval coverage (claimed) | unverified: R@1 / P / R | '
            'robust-window R@1 |\n'
            '|---|---|---|---|---|---|---|---|---|---|---|---|')
    window = {(r['dataset'], r['direction'], r['shift'], r['stride'], r.get('profile', '')): r
              for r in rows if r['preset'] == 'robust-window'}
    lines = [head]
    for r in rows:
        if r['preset'] != 'robust':
            continue
        u = r.get('unverified', {})
        w = window.get((r['dataset'], r['direction'], r['shift'], r['stride'],
                        r.get('profile', '')))
        lines.append(
            f"| {r['dataset']} | {r['direction']} | {r['shift']:+g} | "
            f"{r.get('profile') or r['stride']} | "
            f"{r['recall_at_1']:.3f} | {r['recall_at_100p']:.3f} | {r['share_accepted']:.3f} | "
            f"{precision_text(r['precision_at_threshold'], r['n_accepted'])} | "
            f"{r['recall_at_threshold']:.3f} | {coverage_text(r)} | "
            + (f"{u['recall_at_1']:.3f} / "
               f"{precision_text(u['precision_at_threshold'], u['n_accepted'])} / "
               f"{u['recall_at_threshold']:.3f}" if u else '-')
            + (f" | {w['recall_at_1']:.3f} |" if w else ' | - |'))
    return '\n'.join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.trust_protocol')
    p.add_argument('--datasets', default=','.join(PAIRS))
    p.add_argument('--shifts', default='0,0.15,-0.15')
    p.add_argument('--strides', default='1,2')
    p.add_argument('--window-strides', default='1', help='strides of the robust-window rows')
    p.add_argument('--profiles', default='mixed,ramp,stop-and-go,speed-0.75,speed-1.25,'
                   'speed-2.5,speed-4,ramp-smooth',
                   help='speed profiles (evaluate --speed-profile), stride 1, no shift, '
                        'robust only (only precision is a target there)')
    p.add_argument('--out', type=Path, default=ROOT / 'results' / 'trust' / 'protocol.json')
    p.add_argument('--workdir', type=Path, default=Path('/tmp/mpf_trust'))
    p.add_argument('--timeout', type=float, default=1800.0, help='seconds per run')
    a = p.parse_args(argv)
    a.workdir.mkdir(parents=True, exist_ok=True)
    rows = []
    t0 = time.time()
    for ds in a.datasets.split(','):
        for direction in ('fwd', 'rev'):
            for shift in (float(v) for v in a.shifts.split(',')):
                for stride in (int(v) for v in a.strides.split(',')):
                    presets = ['robust'] + (['robust-window'] if str(stride) in
                                            a.window_strides.split(',') else [])
                    for preset in presets:
                        name = f'{ds}_{direction}_{shift:g}_q{stride}_{preset}.json'
                        rows.append(run(ds, direction, shift, stride, preset,
                                        a.workdir / name, a.timeout))
                        r = rows[-1]
                        print(f"{name}: R@1 {r['recall_at_1']:.3f} P "
                              f"{precision_text(r['precision_at_threshold'], r['n_accepted'])} R "
                              f"{r['recall_at_threshold']:.3f} ({time.time() - t0:.0f} s)",
                              flush=True)
        for direction in ('fwd', 'rev'):
            for profile in (v for v in a.profiles.split(',') if v):
                name = f'{ds}_{direction}_{profile}_robust.json'
                rows.append(run(ds, direction, 0.0, 1, 'robust', a.workdir / name, a.timeout,
                                profile))
                r = rows[-1]
                print(f"{name}: R@1 {r['recall_at_1']:.3f} P "
                      f"{precision_text(r['precision_at_threshold'], r['n_accepted'])} R "
                      f"{r['recall_at_threshold']:.3f} ({time.time() - t0:.0f} s)", flush=True)
    out = {**provenance(argv), 'seconds': round(time.time() - t0), 'rows': rows,
           'table': table(rows)}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))
    print(out['table'])
    return 0


if __name__ == '__main__':
    sys.exit(main())

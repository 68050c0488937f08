"""At what temperature should the published interval read the posterior?

Every development pair, both directions, stride 1 and the speed profiles, the robust preset:
each frame's interval (``decision.decide``) is computed at each candidate factor on the
confidence's temperature, from the same run (the factor changes the interval only, never a
match or a decision). A run's calibration error is the distance of its coverage (the share of
its intervals that hold the true place) from the level they claim. Leave-one-dataset-out:
for each dataset, the factor with the least worst-run error on the two others (ties: the
narrower intervals, the smaller factor), and the held-out dataset's runs at it.

    python -m experiments.interval_study [--factors 1,1.5,2,4] [--datasets ...]
        [--profiles ,mixed,ramp,...] [--out results/trust/interval_study.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.core.decide.decision import decide
from mpf_ros.core.decide.posterior import INTERVAL_LEVEL
from mpf_ros.core.eval.metrics import interval_coverage
from mpf_ros.core.localizer import Localizer
from mpf_ros.tools import evaluate
from mpf_ros.tools.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / 'shared' / 'data'
PAIRS = {'gardens_point': ('day_right', 'night_right'), 'corridor': ('ref', 'query'),
         'nordland_64x32': ('summer', 'winter')}
PROFILES = ',mixed,ramp,stop-and-go,speed-0.75,speed-1.25,speed-2.5,speed-4,ramp-smooth'


def one_run(ds: str, direction: str, profile: str, factors) -> dict:
    """Coverage of every factor's intervals over one run."""
    a, b = PAIRS[ds]
    ref_dir, query_dir = (a, b) if direction == 'fwd' else (b, a)
    argv = ['--reference', str(DATA / ds / ref_dir), '--query', str(DATA / ds / query_dir),
            '--gt', str(DATA / ds / 'ground_truth.csv'), '--preset', 'robust',
            '--methods', 'sad,hog,cnn,cnnd', '--fusion', 'mpf',
            '--cache', str(ROOT / '.mpf_cache')] + (['--speed-profile', profile] if profile
                                                    else [])
    p = argparse.ArgumentParser()
    evaluate.add_arguments(p)
    args = p.parse_args(argv)
    cfg = engine_config_from_preset('robust', methods='sad,hog,cnn,cnnd', fusion='mpf')
    ref, query, gt, _ = evaluate.traverses(args, cfg)
    loc = Localizer(ref, cfg, load_extractor=False)
    intervals = {f: [] for f in factors}
    for i in range(query.n_templates):
        desc = {m: query.descriptors[m][i] for m in loc.methods}
        if query.verification is not None:
            desc['cells'] = query.verification.channel_rows(i)
        r = loc.process_descriptors(desc)
        plain = loc.last_unverified if loc.verifier is not None else r
        belief = loc.engine.belief() if plain.localized else None
        for f in factors:
            d = decide(plain, belief, loc.last_verdict, cfg, ref.n_templates, f)
            intervals[f].append((d.interval_low, d.interval_high)
                                if d.localized and d.interval_low >= 0 else None)
    return {'dataset': ds, 'direction': f'{ref_dir} -> {query_dir}', 'profile': profile,
            'by_factor': {str(f): interval_coverage(intervals[f], gt, INTERVAL_LEVEL)
                          for f in factors}}


def worst(rows, f: str) -> float:
    return max(abs(r['by_factor'][f]['interval_coverage'] - INTERVAL_LEVEL) for r in rows
               if r['by_factor'][f]['interval_coverage'] is not None)


def table(rows, factors, folds) -> str:
    head = '| dataset | direction | profile | ' + ' | '.join(
        f'coverage at {f}x (median width)' for f in factors) + ' |'
    out = [head, '|---' * (3 + len(factors)) + '|']
    for r in rows:
        cells = []
        for f in factors:
            c = r['by_factor'][str(f)]
            cells.append('-' if c['interval_coverage'] is None else
                         f"{c['interval_coverage']:.3f} ({c['interval_median_width']:g})")
        out.append(f"| {r['dataset']} | {r['direction']} | {r['profile'] or 'stride 1'} | "
                   + ' | '.join(cells) + ' |')
    out.append('')
    out += [f"Held out {ds}: chosen {v['chosen']}x on {', '.join(v['trained_on'])} (worst-run "
            f"error there {v['train_worst']:.3f}); held-out worst-run error {v['held_out_worst']:.3f}"
            f" (at 1x: {v['held_out_worst_at_1']:.3f}). Claimed level {INTERVAL_LEVEL}."
            for ds, v in folds.items()]
    return '\n'.join(out)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.interval_study')
    p.add_argument('--factors', default='1,1.5,2,4')
    p.add_argument('--datasets', default=','.join(PAIRS))
    p.add_argument('--profiles', default=PROFILES)
    p.add_argument('--out', type=Path, default=ROOT / 'results' / 'trust' / 'interval_study.json')
    a = p.parse_args(argv)
    factors = [float(v) for v in a.factors.split(',')]
    keys = [str(f) for f in factors]
    rows, t0 = [], time.time()
    for ds in a.datasets.split(','):
        for direction in ('fwd', 'rev'):
            for profile in a.profiles.split(','):
                rows.append(one_run(ds, direction, profile, factors))
                print(f"{ds} {direction} {profile or 'stride 1'}: " + '  '.join(
                    f"{k}x {rows[-1]['by_factor'][k]['interval_coverage']}" for k in keys)
                    + f' ({time.time() - t0:.0f} s)', flush=True)
    folds = {}
    names = list(dict.fromkeys(r['dataset'] for r in rows))
    for held in names:
        train = [r for r in rows if r['dataset'] != held]
        test = [r for r in rows if r['dataset'] == held]
        if not train:
            continue
        chosen = min(keys, key=lambda k: (round(worst(train, k), 6), float(k)))
        folds[held] = {'chosen': float(chosen), 'trained_on': [n for n in names if n != held],
                       'train_worst': worst(train, chosen),
                       'held_out_worst': worst(test, chosen),
                       'held_out_worst_at_1': worst(test, keys[0])}
    out = {**provenance('python -m experiments.interval_study ' + ' '.join(argv)),
           'seconds': round(time.time() - t0), 'level': INTERVAL_LEVEL, 'factors': factors,
           'rows': rows, 'leave_one_dataset_out_folds': folds,
           'table': table(rows, factors, folds)}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))
    print(out['table'])
    return 0


if __name__ == '__main__':
    sys.exit(main())

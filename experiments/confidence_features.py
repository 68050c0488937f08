"""Per-frame evidence of the engine's confidence, for the study of a self-calibrating one.

Runs the robust preset (verification on, so that both the engine's own result and the
verified one are known) over every run of the trust protocol (dataset, direction, viewpoint
shift, query stride) exactly as ``evaluate`` does, and stores for every frame: the engine's
match, confidence, evidence share, gates (evidence seen, continuity), whether it was right,
verification's verdict and the final result; and the newest column of accumulated scores
around the match (the score differences of the K best templates outside +-R of it, with
their offsets, and robust statistics of all of them). One ``.npz`` a run.

    python -m experiments.confidence_features --out /tmp/conf [--datasets ...]
        [--set key=value ...] [--shifts 0,0.15,-0.15] [--strides 1,2]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from experiments.trust_protocol import DATA, PAIRS, ROOT

K = 256  # the best templates outside the radius kept a frame


def parse_value(text: str):
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return {'true': True, 'false': False}.get(text.lower(), text)


def evaluate_args(ds: str, direction: str, shift: float, stride: int, profile: str = ''):
    from mpf_ros.tools.evaluate import add_arguments
    a, b = PAIRS[ds]
    ref, query = (a, b) if direction == 'fwd' else (b, a)
    p = argparse.ArgumentParser()
    add_arguments(p)
    argv = ['--reference', str(DATA / ds / ref), '--query', str(DATA / ds / query),
            '--gt', str(DATA / ds / 'ground_truth.csv'), '--preset', 'robust',
            '--methods', 'sad,hog,cnn,cnnd', '--fusion', 'mpf',
            '--cache', str(ROOT / '.mpf_cache'), '--query-stride', str(stride)]
    if shift:
        argv += ['--query-viewpoint-shift', str(shift)]
    if profile:
        argv += ['--speed-profile', profile]
    return p.parse_args(argv), f'{ref} -> {query}'


def run(ds: str, direction: str, shift: float, stride: int, overrides: dict,
        profile: str = '') -> dict:
    from mpf_ros.core.config import engine_config_from_preset
    from mpf_ros.core.localizer import Localizer
    from mpf_ros.tools.evaluate import traverses
    args, label = evaluate_args(ds, direction, shift, stride, profile)
    cfg = engine_config_from_preset('robust', **{'verify': True, **overrides})
    ref, query, gt, _ = traverses(args, cfg)
    loc = Localizer(ref, cfg, load_extractor=False)
    cells = query.verification if cfg.verify else None
    n, R = query.n_templates, cfg.confidence_radius
    out = {k: np.zeros(n, bool) for k in ('loc', 'gate', 'cont', 'eng_acc', 'eng_ok', 'ver',
                                          'fin_ok', 'fin_acc', 'has_match')}
    out.update({k: np.full(n, -1, np.int32) for k in ('match', 'fin_t', 'n_out')})
    out.update({k: np.full(n, np.nan, np.float32) for k in (
        'conf', 'evid', 'speed', 'fm', 'mean_out', 'std_out', 'median_out', 'mad_out', 'ratio')})
    out['d_in'] = np.full((n, 2 * R + 1), np.inf, np.float32)
    out['d_out'] = np.full((n, K), np.inf, np.float32)
    out['off_out'] = np.zeros((n, K), np.int32)
    for i in range(n):
        desc = {m: query.descriptors[m][i] for m in loc.methods}
        if cells is not None:
            desc['cells'] = cells.channel_rows(i)
        res = loc.process_descriptors(desc)
        eng = loc.last_unverified if cells is not None else res
        out['has_match'][i] = gt.has_match(i)
        out['fin_acc'][i] = res.accepted
        out['ver'][i] = res.verified
        if not eng.localized:
            continue
        e = loc.engine
        m = eng.template
        out['loc'][i] = True
        out['match'][i], out['conf'][i] = m, eng.confidence
        out['evid'][i], out['speed'][i] = e.confidence_evidence, eng.speed
        out['gate'][i] = cfg.past_gate(e.evidence_seen)
        out['cont'][i] = eng.continues
        out['eng_acc'][i] = eng.accepted
        out['eng_ok'][i] = gt.correct(i, m)
        out['fin_t'][i] = res.template
        out['fin_ok'][i] = gt.correct(i, res.template)
        out['ratio'][i] = res.verify_ratio
        final = e.final_scores().astype(np.float64)
        d = final[m] - final
        lo, hi = max(0, m - R), min(len(final), m + R + 1)
        out['d_in'][i, lo - (m - R):hi - (m - R)] = d[lo:hi]
        mask = np.ones(len(final), bool)
        mask[lo:hi] = False
        wrong = final[mask]
        idx = np.flatnonzero(mask)
        out['n_out'][i] = len(wrong)
        if len(wrong):
            k = min(K, len(wrong))
            top = np.argpartition(d[idx], k - 1)[:k]
            top = top[np.argsort(d[idx][top])]
            out['d_out'][i, :k] = d[idx][top]
            out['off_out'][i, :k] = idx[top] - m
            med = np.median(wrong)
            out['mean_out'][i], out['std_out'][i] = wrong.mean(), wrong.std()
            out['median_out'][i] = med
            out['mad_out'][i] = np.median(np.abs(wrong - med))
            out['fm'][i] = final[m]
    return {'arrays': out, 'label': label, 'n_templates': ref.n_templates,
            'engine': cfg.to_dict()}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.confidence_features')
    p.add_argument('--datasets', default=','.join(PAIRS))
    p.add_argument('--shifts', default='0,0.15,-0.15')
    p.add_argument('--strides', default='1,2')
    p.add_argument('--profiles', default='',
                   help='speed profiles (evaluate --speed-profile) run beside, stride 1, no shift')
    p.add_argument('--directions', default='fwd,rev')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='an engine setting over the robust preset (an ablation row)')
    p.add_argument('--out', type=Path, required=True)
    a = p.parse_args(argv)
    overrides = {}
    for item in a.set:
        key, _, value = item.partition('=')
        overrides[key.strip()] = parse_value(value.strip())
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    jobs = [(ds, d, float(shift), int(stride), '') for ds in a.datasets.split(',')
            for d in a.directions.split(',') for shift in a.shifts.split(',') if shift
            for stride in a.strides.split(',') if stride]
    jobs += [(ds, d, 0.0, 1, prof) for ds in a.datasets.split(',')
             for d in a.directions.split(',') for prof in a.profiles.split(',') if prof]
    for ds, direction, shift, stride, profile in jobs:
        r = run(ds, direction, shift, stride, overrides, profile)
        name = f'{ds}_{direction}_{shift:g}_q{stride}' + \
            (f'_{profile}' if profile else '')
        meta = {'dataset': ds, 'direction': r['label'], 'shift': shift,
                'stride': stride, 'profile': profile, 'overrides': overrides,
                'n_templates': r['n_templates'], 'engine': r['engine']}
        np.savez_compressed(a.out / f'{name}.npz', meta=json.dumps(meta),
                            **r['arrays'])
        x = r['arrays']
        acc = x['fin_acc']
        print(f'{name}: R@1 {x["eng_ok"].mean():.3f} accepted {acc.sum()} '
              f'wrong {(acc & ~x["fin_ok"]).sum()} ({time.time() - t0:.0f} s)',
              flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())

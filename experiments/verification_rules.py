"""Acceptance rules over the verification study's per-frame features (study helper)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

SH = np.arange(-4, 5)


def load(npz: Path):
    z = np.load(npz)
    cols = list(z['cols'])
    rows = z['rows']
    d = {c: rows[:, i] for i, c in enumerate(cols)}
    d['sums'] = np.stack([d[f'sum{s}'] for s in SH], 1)
    d['oks'] = np.stack([d[f'ok{s}'] for s in SH], 1).astype(bool)
    d['null1'], d['nullL'], d['n'] = z['null1'], z['nullL'], int(z['n_templates'])
    d['dec'] = np.stack([d[c] for c in cols if c.startswith('dec')], 1) if any(
        c.startswith('dec') for c in cols) else None
    return d


def online_tau(dec, q: float, min_pool: int):
    """Per frame, the q-quantile (q >= 1: the maximum) of the decoy sums of every frame so far,
    the current one included; inf until min_pool decoys have been seen."""
    out = np.full(len(dec), np.inf)
    pool = []
    for t in range(len(dec)):
        pool.extend(dec[t])
        if len(pool) >= min_pool:
            out[t] = max(pool) if q >= 1 else np.quantile(pool, q)
    return out


def peak_ratio(sums, best, r: int = 2):
    """Per frame, the best shift's sum over the largest sum more than r shifts from it."""
    idx = np.arange(sums.shape[1])
    far = np.abs(idx[None] - best[:, None]) > r
    other = np.where(far, sums, -np.inf).max(1)
    return sums[np.arange(len(sums)), best] / np.maximum(other, 1)


def evaluate(d, rule: str, q: float = 0.99, margin: float = 1.0, lam: float = 0.0,
             min_pool: int = 40, rho: float = 0.0, r: int = 2, cmin: float = 0.0,
             align: bool = True, keep_engine: bool = False):
    sums, oks = d['sums'], d['oks']
    best = sums.argmax(1)
    # ties: prefer the smallest shift
    centre = 4
    top = sums.max(1, keepdims=True)
    cand = np.where(sums == top, -np.abs(SH)[None], -99)
    best = cand.argmax(1)
    if lam:
        pen = sums - lam * np.abs(SH)[None] * sums.max(1, keepdims=True) / 10
        best = pen.argmax(1)
    s_best = sums[np.arange(len(sums)), best]
    tau = np.quantile(d['nullL'], q) * margin
    acc0 = d['accepted'].astype(bool)
    ok0 = oks[:, centre]
    okb = oks[np.arange(len(oks)), best]
    hm = d['has_match'].astype(bool)
    if rule == 'engine':
        report, acc = ok0, acc0
    elif rule == 'aligned':
        report, acc = okb, acc0
    elif rule == 'verified':
        report, acc = okb, s_best >= tau
    elif rule == 'engine|verified':
        report, acc = okb, acc0 | (s_best >= tau)
    elif rule == 'decoy':
        tau_t = online_tau(d['dec'], q, min_pool) * margin
        report, acc = okb, s_best > tau_t
    elif rule == 'engine|decoy':
        tau_t = online_tau(d['dec'], q, min_pool) * margin
        report, acc = okb, acc0 | (s_best > tau_t)
    elif rule == 'hybrid':  # the aligned template only where verification accepts
        tau_t = online_tau(d['dec'], q, min_pool) * margin
        if not align:
            best = np.full(len(sums), centre)
            s_best = sums[:, centre]
            okb = ok0
        ver = (s_best > tau_t) & (peak_ratio(sums, best, r) > rho) & (d['confidence'] >= cmin)
        report, acc = np.where(ver, okb, ok0), acc0 | ver
        if keep_engine:  # an accepted engine match is reported as the engine has it
            report = np.where(acc0, ok0, report)
    elif rule == 'engine|verified0':  # verify without aligning
        report, acc = ok0, acc0 | (sums[:, centre] >= tau)
    n_m = hm.sum()
    return {'r1': report[hm].sum() / n_m, 'acc': acc.sum(), 'wrong': (acc & ~report).sum(),
            'prec': (acc & report).sum() / acc.sum() if acc.sum() else 1.0, 'rec': (acc & report).sum() / n_m,
            'tau': tau}


if __name__ == '__main__':
    files = sorted(Path(sys.argv[1]).glob(sys.argv[2] if len(sys.argv) > 2 else '*.npz'))
    q = float(sys.argv[3]) if len(sys.argv) > 3 else 0.99
    for f in files:
        d = load(f)
        out = [f.stem[:42].ljust(42)]
        for rule in ('engine', 'aligned', 'decoy', 'engine|decoy'):
            e = evaluate(d, rule, q)
            out.append(f"{rule[:10]}: R1 {e['r1']:.3f} P {e['prec']:.3f} R {e['rec']:.3f} w{e['wrong']:<3d}")
        out.append(f"tau {e['tau']:.0f} null max {d['nullL'].max():.0f}")
        print(' | '.join(out))

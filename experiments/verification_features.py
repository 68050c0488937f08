"""Per-frame verification evidence for the evaluate runs of the verification study.

For every run JSON (evaluate --json, with each match's path) it scores, per frame, the dense
CNN cells of the query frames along the matched path against the templates the path names,
shifted by -4..+4 templates, and samples the map's own null (template k against template j,
|j - k| > r_window, along diagonals of the same length). Writes one .npz per run.

Usage: python experiments/verification_features.py RUN.json [...] --out DIR
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dense_cache import dense_maps, ROOT  # noqa: E402
sys.path.insert(0, str(ROOT))
from mpf_ros.core.eval.metrics import GroundTruth  # noqa: E402
from mpf_ros.core.decide.verify import inliers  # noqa: E402
from mpf_ros.core.describe.cells import unit_cells  # noqa: E402

SHIFTS = np.arange(-4, 5)
L = 5


def run_features(run: dict, model: str, thr: float, r_window: int = 10, n_null: int = 400,
                 seed: int = 0) -> dict:
    ref_maps = dense_maps(Path(run['reference']), 0.0)
    q_maps = dense_maps(Path(run['query']), float(run.get('query_viewpoint_shift') or 0.0))
    grid = ref_maps.shape[2:]
    R = [unit_cells(x) for x in ref_maps]
    Q = {}
    n = len(R)
    cache: dict[tuple[int, int], int] = {}

    def inl(src: int, k: int) -> int:
        key = (src, k)
        if key not in cache:
            if src not in Q:
                Q[src] = unit_cells(q_maps[src])
            cache[key] = inliers(Q[src], R[k], grid, thr, model)
        return cache[key]

    matches = run['matches']
    srcs = [m['source_frame'] for m in matches]
    gt_path = Path(ROOT / '..' / 'shared' / 'data' / Path(run['reference']).parts[-2]
                   / 'ground_truth.csv')
    gt = GroundTruth.from_csv(str(gt_path), max(srcs) + 1)
    rows = []
    decoys = [round(n * f) for f in (0.2, 0.4, 0.6, 0.8)]
    for t, m in enumerate(matches):
        if m['status'] != 'localized':
            continue
        path = m['path']
        k = m['template']
        sums = []
        for s in SHIFTS:
            tot = 0
            for i in range(min(L, len(path), t + 1)):
                kk = path[-1 - i] + s
                if 0 <= kk < n:
                    tot += inl(srcs[t - i], kk)
            sums.append(tot)
        sums = np.array(sums)
        dec = []
        for d in decoys:
            tot = 0
            for i in range(min(L, len(path), t + 1)):
                tot += inl(srcs[t - i], (path[-1 - i] + d) % n)
            dec.append(tot)
        corr = [bool(0 <= k + s < n and gt.correct(srcs[t], int(k + s))) for s in SHIFTS]
        rows.append((t, srcs[t], k, m['confidence'], m['accepted'], gt.has_match(srcs[t]),
                     inl(srcs[t], k), *sums, *corr, *dec))
    # the map's own null: template k against j, |j - k| > r_window, summed along a diagonal
    rng = np.random.default_rng(seed)
    null1, nullL = [], []
    Rq = {}
    for _ in range(n_null):
        k = int(rng.integers(L - 1, n))
        j = int(rng.integers(L - 1, n))
        if abs(j - k) <= r_window:
            continue
        vals = [inliers(R[k - i], R[j - i], grid, thr, model) for i in range(L)]
        null1.append(vals[0])
        nullL.append(sum(vals))
    cols = ['frame', 'source', 'template', 'confidence', 'accepted', 'has_match', 'inl']
    cols += [f'sum{s}' for s in SHIFTS] + [f'ok{s}' for s in SHIFTS]
    cols += [f'dec{i}' for i in range(len(decoys))]
    return {'rows': np.array(rows, dtype=np.float64), 'cols': np.array(cols),
            'null1': np.array(null1), 'nullL': np.array(nullL), 'n_templates': n}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument('runs', nargs='+', type=Path)
    p.add_argument('--out', type=Path, required=True)
    p.add_argument('--model', default='similarity')
    p.add_argument('--threshold', type=float, default=1.0)
    a = p.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    for r in a.runs:
        o = a.out / (r.stem + '.npz')
        if o.exists():
            continue
        f = run_features(json.loads(r.read_text()), a.model, a.threshold)
        np.savez(o, **f)
        print(r.stem, len(f['rows']), 'frames', flush=True)


if __name__ == '__main__':
    main()

"""The fast path's matching with every coarse index ranked in one int8 product (``fast_index.Ranking``,
the default) against one product per index (``one_product=False``, the way before), both in
one process on the same synthetic map, in interleaved rounds, each frame matched right after
an extraction of a real image (the CNN's forward pass flushes the caches, as in the node).

    .venv/bin/python scripts/bench_ranking.py --n 100000 --preset paper --threads 1

Prints the median over the rounds of each variant's median matching time and the median of
the per-round ratios (a burst of host noise lands on both variants of a round), and the
coarse ranking alone (median of calls, each after a pass over 64 MB). The map is
written as ``bench`` writes one (compact) to ``--workdir`` and reused when it is there.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--n', type=int, default=100000, help='map size')
    p.add_argument('--preset', default='paper')
    p.add_argument('--threads', type=int, default=0,
                   help='torch threads (0: torch default, all cores; the node uses 1)')
    p.add_argument('--rounds', type=int, default=20)
    p.add_argument('--frames', type=int, default=8, help='frames per variant and round')
    p.add_argument('--image', default='../shared/data/gardens_point/day_right/Image050.jpg',
                   help='a real image to extract from between frames (else noise)')
    p.add_argument('--workdir', default='/tmp', help='folder for the synthetic map')
    args = p.parse_args()

    import torch

    from mpf_ros.core.config import ExtractorConfig, engine_config_from_preset
    from mpf_ros.core.describe.extractor import FeatureExtractor
    from mpf_ros.core.describe.imageops import load_rgb, resize
    from mpf_ros.core.localizer import Localizer
    from mpf_ros.core.map.store import TemplateStore
    from mpf_ros.tools import bench
    if args.threads:
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(1)
    ecfg = ExtractorConfig(methods=('sad', 'hog', 'cnn', 'cnnd'))
    ex = FeatureExtractor(ecfg)
    path = Path(args.workdir) / f'mpf_bench_ranking_{args.n}.npz'
    if not path.exists():
        print(f'writing a synthetic map of {args.n} templates to {path}', flush=True)
        bench.write_synthetic_map(path, args.n, ecfg, ex, 'compact', rng)
    image = Path(args.image)
    frame = resize(load_rgb(image), 640, 480, 'area') if image.is_file() else \
        (rng.random((480, 640, 3)) * 255).astype(np.uint8)
    store = TemplateStore.load(path)
    cfg = engine_config_from_preset(args.preset)
    variants = {name: Localizer(store, cfg, extractor=ex, search='fast',
                                fast_options={'one_product': one},
                                check_frame_aspect=False)
                for name, one in (('one product', True), ('a product per index', False))}
    route = bench.route_queries(store, rng)
    for loc in variants.values():
        for i in range(cfg.s_max + 5):
            loc.process_descriptors(route[i % len(route)])
    times = {name: [] for name in variants}
    extract = []
    k = 0
    names = list(variants)
    for r in range(args.rounds):
        for name in (names if r % 2 == 0 else names[::-1]):
            per = []
            for _ in range(args.frames):
                t0 = time.perf_counter()
                ex.extract(frame)
                t1 = time.perf_counter()
                variants[name].process_descriptors(route[k % len(route)])
                per.append(time.perf_counter() - t1)
                extract.append(t1 - t0)
                k += 1
            times[name].append(float(np.median(per)) * 1e3)
    # the ranking alone, its inputs fixed, the caches flushed before each call (by a pass over
    # 64 MB, as the CNN's forward pass flushes them between frames)
    flush = np.ones(2 ** 23)
    desc = route[0]
    alone = {}
    for name, loc in variants.items():
        eng = loc.fast
        q = eng.rows.prepare(desc)
        feats = [c.query_feature(q, desc) for c in eng.ranking.indices]
        per = []
        for _ in range(args.rounds * 2):
            flush.sum()
            t0 = time.perf_counter()
            eng.ranking.scores(feats)
            per.append(time.perf_counter() - t0)
        alone[name] = float(np.median(per)) * 1e3
    a, b = (np.array(times[n]) for n in names)
    print(f'{args.preset} preset, N = {args.n}, torch threads {torch.get_num_threads()}, '
          f'{args.rounds} rounds of {args.frames} frames: matching right after an extraction '
          f'{np.median(a):.2f} ms with {names[0]}, {np.median(b):.2f} ms with {names[1]}; '
          f'per-round ratio median {np.median(a / b):.3f} (range {np.min(a / b):.3f} .. '
          f'{np.max(a / b):.3f}); extraction {np.median(extract) * 1e3:.1f} ms; the coarse '
          f'ranking alone, caches flushed: {alone[names[0]]:.2f} ms with {names[0]}, '
          f'{alone[names[1]]:.2f} ms with {names[1]}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

"""``python -m mpf_ros bench``: extraction, matching and end-to-end times on this machine.

"Matching" is everything after extraction for one frame with a full sequence buffer: the
distances to all N templates for every method in use, normalisation, emission, fusion, the
dynamic-length Viterbi and the quality score. Large N use synthetic descriptors with the real
shapes and dtypes (random values do not change the work done).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import resource
import time
from pathlib import Path

import numpy as np

from mpf_ros.core.config import ExtractorConfig, engine_config_from_preset
from mpf_ros.core.engine import MPFEngine, build_matchers
from mpf_ros.core.extractor import FeatureExtractor
from mpf_ros.core.imageops import resize, to_grey
from mpf_ros.core.methods.cnn import argmax_coordinates, pooled_max
from mpf_ros.core.methods.hog import hog_descriptor
from mpf_ros.core.methods.sad import sad_descriptor


def _time(fn, repeat: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) * 1000.0 / repeat


def _rss_mb() -> float:
    with open('/proc/self/statm') as f:
        return int(f.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / 2 ** 20


def synthetic_descriptors(n: int, channels: int, grid: tuple[int, int], rng) -> dict:
    return {
        'sad': rng.integers(0, 256, (n, 2048), dtype=np.uint8),
        'hog': rng.random((n, 6156), dtype=np.float32) * 0.2,
        'cnn': rng.random((n, 5 * channels), dtype=np.float32),
        'cnnd': np.stack([rng.integers(0, grid[0], (n, channels)),
                          rng.integers(0, grid[1], (n, channels))], axis=2).astype(np.int16),
    }


def main(args) -> int:
    rng = np.random.default_rng(0)
    ecfg = ExtractorConfig(methods=args.methods)
    if args.threads:
        ecfg = dataclasses.replace(ecfg, cnn=dataclasses.replace(ecfg.cnn, threads=args.threads))
    cfg = engine_config_from_preset(args.preset, methods=args.methods, fusion=args.fusion)
    ex = FeatureExtractor(ecfg)
    frame = (rng.random((480, 640, 3)) * 255).astype(np.uint8)
    if args.image:
        from mpf_ros.core.imageops import load_rgb
        frame = resize(load_rgb(Path(args.image)), 640, 480, 'area')
    grey = to_grey(frame)
    r = args.repeat
    ext = {}
    ext['grey'] = _time(lambda: to_grey(frame), r)
    if 'sad' in cfg.methods:
        ext['sad'] = _time(lambda: sad_descriptor(
            resize(grey, 64, 32, ecfg.resize), ecfg.sad), r)
    if 'hog' in cfg.methods:
        ext['hog'] = _time(lambda: hog_descriptor(
            resize(grey, 640, 320, ecfg.resize), ecfg.hog), r)
    if ecfg.uses_cnn:
        ext['cnn_forward'] = _time(lambda: ex.backbone.feature_map(frame), r)
        fmap = ex.backbone.feature_map(frame)
        ext['cnn_pool_and_argmax'] = _time(lambda: (pooled_max(fmap), argmax_coordinates(fmap)),
                                           r)
    ext['all_four'] = _time(lambda: ex.extract(frame), r)
    desc = ex.extract(frame)
    channels = ex.backbone.channels if ex.backbone else 112
    grid = ex.backbone.grid if ex.backbone else (14, 14)
    per_template = {'sad': 2048, 'hog': 6156 * 4, 'cnn': 5 * channels * 4, 'cnnd': channels * 4}
    map_bytes = sum(per_template[m] for m in cfg.methods)

    out = {'machine': {'cpu': platform.processor() or platform.machine(),
                       'cores': os.cpu_count(), 'python': platform.python_version()},
           'methods': list(cfg.methods), 'fusion': cfg.fusion, 'hog_storage': args.hog_storage,
           'preset': args.preset,
           'extraction_ms': ext, 'matching_ms': {}, 'engine_ms': {}, 'engine_ms_by_preset': {},
           'end_to_end_ms': {}, 'peak_rss_mb': {},
           'matcher_memory_mb': {}, 'map_bytes_per_template': map_bytes}
    print('extraction (640x480 rgb8, ms): ' + ', '.join(f'{k} {v:.2f}' for k, v in ext.items()))
    for n in args.n:
        base = _rss_mb()
        templates = synthetic_descriptors(n, channels, grid, rng)
        matchers = build_matchers(templates, cfg.methods, grid, args.hog_storage)
        del templates
        mem = _rss_mb() - base
        engine = MPFEngine(n, cfg)
        queries = [synthetic_descriptors(1, channels, grid, rng) for _ in range(4)]

        def match(i=[0]):
            q = queries[i[0] % 4]
            i[0] += 1
            engine.step({m: matchers[m].distances(q[m][0]) for m in cfg.methods})

        for _ in range(cfg.s_max + 1):
            match()
        reps = max(10, min(r, int(4e5 // n) + 5))
        t_match = _time(match, reps, warmup=0)
        # The engine alone (normalisation, fusion, Viterbi, quality) on precomputed distances,
        # for this preset and the paper preset in turn (interleaved rounds, best round each):
        # the one part of a frame where presets differ, timed so that host noise hits both.
        dists = [{m: matchers[m].distances(q[m][0]) for m in cfg.methods} for q in queries]
        engines = {name: MPFEngine(n, engine_config_from_preset(
            name, methods=args.methods, fusion=args.fusion)) for name in dict.fromkeys(
                ['paper', *args.compare.split(','), args.preset]) if name}
        best = {name: float('inf') for name in engines}
        for _ in range(5):
            for name, eng in engines.items():
                def engine_only(i=[0], eng=eng):
                    eng.step(dists[i[0] % 4])
                    i[0] += 1
                best[name] = min(best[name], _time(engine_only, reps, warmup=cfg.s_max))
        t_engine = best[args.preset]
        for name, t in best.items():
            out['engine_ms_by_preset'].setdefault(name, {})[str(n)] = t

        def e2e():
            d = ex.extract(frame)
            engine.step({m: matchers[m].distances(d[m] if m in d else desc[m])
                         for m in cfg.methods})
        t_e2e = _time(e2e, max(3, reps // 2), warmup=1)
        if args.contention and n == args.n[0]:
            out['contention'] = contention(e2e, args.contention, max(3, reps // 2))
        out['matching_ms'][str(n)] = t_match
        out['engine_ms'][str(n)] = t_engine
        out['end_to_end_ms'][str(n)] = t_e2e
        out['matcher_memory_mb'][str(n)] = mem
        out['peak_rss_mb'][str(n)] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f'N={n:6d}: matching {t_match:7.2f} ms, end to end {t_e2e:7.2f} ms, matcher '
              f'memory {mem:7.1f} MB, peak RSS {out["peak_rss_mb"][str(n)]:7.0f} MB', flush=True)
        print('          engine alone (best of 5 interleaved rounds): ' + ', '.join(
            f'{name} {t:.2f} ms' for name, t in best.items()), flush=True)
        del matchers, engine, engines
    print(f'map bytes per template: {map_bytes}')
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


def contention(step, busy: int, reps: int, rounds: int = 3) -> dict:
    """End-to-end time alone and beside ``busy`` processes that each keep a core busy, in
    alternating rounds (best of each), so that host noise hits both sides."""
    import subprocess
    import sys
    alone, loaded = float('inf'), float('inf')
    for _ in range(rounds):
        alone = min(alone, _time(step, reps, warmup=1))
        procs = [subprocess.Popen([sys.executable, '-c', 'while True: pass'])
                 for _ in range(busy)]
        try:
            time.sleep(0.3)
            loaded = min(loaded, _time(step, reps, warmup=1))
        finally:
            for proc in procs:
                proc.kill()
                proc.wait()
    print(f'contention: end to end {alone:.2f} ms alone, {loaded:.2f} ms beside {busy} busy '
          f'process(es): {loaded / alone:.2f}x', flush=True)
    return {'busy_processes': busy, 'end_to_end_ms_alone': alone,
            'end_to_end_ms_busy': loaded, 'ratio': loaded / alone}


def add_arguments(p) -> None:
    p.add_argument('--n', type=int, nargs='+', default=[1000, 4000, 20000, 100000],
                   help='map sizes to time')
    p.add_argument('--methods', default='sad,hog,cnn,cnnd')
    p.add_argument('--fusion', choices=['none', 'mpf', 'mpf-code', 'weighted'],
                   help="default: the preset's")
    p.add_argument('--preset', default='paper', help='engine preset (paper, robust, '
                   'robust-window)')
    p.add_argument('--compare', default='robust-window', help='presets whose engine alone is '
                   'timed beside the paper and --preset ones (comma separated)')
    p.add_argument('--hog-storage', default='int8', choices=['int8', 'float32'])
    p.add_argument('--repeat', type=int, default=30)
    p.add_argument('--image', type=Path, help='a real image to extract from (else noise)')
    p.add_argument('--json', type=Path, help='write the figures as JSON')
    p.add_argument('--threads', type=int, default=0, help="torch threads for the CNN and the "
                   "matchers' products (0 = torch's default, all cores; the node's cnn_threads "
                   'default is 1)')
    p.add_argument('--contention', type=int, default=0, metavar='N', help='also time end to '
                   'end at the first map size beside N processes that each keep a core busy, '
                   'alternating with runs alone, and print both')

"""``python -m mpf_ros bench``: extraction, matching and end-to-end times on this machine.

"Matching" is everything after extraction for one frame with a full sequence buffer: the
distances (to all N templates on the exact path, to the active set on the fast path) for every
method in use, normalisation, emission, fusion, the sequence model and the quality score.

Each map size runs in a fresh process (``run_child``), so that its peak RSS is its own, on a
synthetic map of that size written to disk as ``build-map`` writes one (``--map-codec``, random
descriptors of the real shapes, generated directly in their stored form) and loaded as the node
loads it. Queries follow a route through the map (consecutive templates with sensor noise), and
"lost" queries are random.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import platform
import resource
import time
from pathlib import Path

import numpy as np

from mpf_ros.core.config import EngineConfig, ExtractorConfig, engine_config_from_preset
from mpf_ros.core.sequence.engine import MPFEngine
from mpf_ros.core.describe.extractor import FeatureExtractor
from mpf_ros.core.describe.imageops import resize, to_grey
from mpf_ros.core.describe.cnn import argmax_coordinates, pooled_max
from mpf_ros.core.describe.hog import hog_descriptor
from mpf_ros.core.describe.sad import sad_descriptor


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


def _peak_rss_mb() -> float:
    """This process's own peak RSS: ``VmHWM`` (reset at exec). ``ru_maxrss`` is not: Linux
    carries it over fork and exec, so a child started by a parent that held a large synthetic
    map would report the parent's size."""
    try:
        with open('/proc/self/status') as f:
            for line in f:
                if line.startswith('VmHWM:'):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def synthetic_descriptors(n: int, channels: int, grid: tuple[int, int], rng) -> dict:
    return {
        'sad': rng.integers(0, 256, (n, 2048), dtype=np.uint8),
        'hog': rng.random((n, 6156), dtype=np.float32) * 0.2,
        'cnn': rng.random((n, 5 * channels), dtype=np.float32),
        'cnnd': np.stack([rng.integers(0, grid[0], (n, channels)),
                          rng.integers(0, grid[1], (n, channels))], axis=2).astype(np.int16),
    }


def _setup(args, rng):
    """``(extractor config, engine config, extractor, 640x480 rgb8 frame)`` of a run (the
    parent's and each child's)."""
    ecfg = ExtractorConfig(methods=args.methods)
    if args.threads:
        ecfg = dataclasses.replace(ecfg, cnn=dataclasses.replace(ecfg.cnn, threads=args.threads))
    cfg = engine_config_from_preset(args.preset, methods=args.methods, fusion=args.fusion)
    ex = FeatureExtractor(ecfg)
    frame = (rng.random((480, 640, 3)) * 255).astype(np.uint8)
    if args.image:
        from mpf_ros.core.describe.imageops import load_rgb
        frame = resize(load_rgb(Path(args.image)), 640, 480, 'area')
    return ecfg, cfg, ex, frame


def main(args) -> int:
    if args.child_map:
        return child(args)
    rng = np.random.default_rng(0)
    ecfg, cfg, ex, frame = _setup(args, rng)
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
    by_backend = extraction_by_backend(ecfg, frame, grey, r) if ecfg.uses_cnn else {}
    contended = contention(lambda: ex.extract(frame), 1, max(3, r // 3),
                           label='extraction (all four)', key='all_four') \
        if args.contention and ecfg.uses_cnn else None

    out = {'machine': {'cpu': platform.processor() or platform.machine(),
                       'cores': os.cpu_count(), 'python': platform.python_version()},
           'methods': list(cfg.methods), 'fusion': cfg.fusion, 'hog_storage': args.hog_storage,
           'preset': args.preset, 'map_codec': args.map_codec, 'search': args.search,
           'extraction_ms': ext, 'cnn_backend': getattr(ex.backbone, 'runtime', None),
           'extraction_ms_by_backend': by_backend,
           'matching_ms': {}, 'engine_ms': {}, 'engine_ms_by_preset': {},
           'end_to_end_ms': {}, 'peak_rss_mb': {},
           'matcher_memory_mb': {}, 'map_bytes_per_template': {}, 'search_used': {},
           'by_search': {}}
    print('extraction (640x480 rgb8, ms): ' + ', '.join(f'{k} {v:.2f}' for k, v in ext.items()))
    for name, figures in by_backend.items():
        print(f'  {name:12s}: ' + ', '.join(f'{k} {v:.2f}' for k, v in figures.items()))
    if 'torch' in by_backend and len(by_backend) > 1:
        base = by_backend['torch']
        for name, figures in by_backend.items():
            if name != 'torch':
                print(f'  {name} over torch: cnn_forward '
                      f'{figures["cnn_forward"] / base["cnn_forward"]:.2f}x, all_four '
                      f'{figures["all_four"] / base["all_four"]:.2f}x')
    if contended is not None:
        out['extraction_contention'] = contended
    modes = ['exact', 'fast'] if args.search == 'both' else [args.search]
    import tempfile
    for n in args.n:
        with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
            map_path = Path(tmp) / 'map.npz'
            t0 = time.perf_counter()
            write_synthetic_map(map_path, n, ecfg, ex, args.map_codec, rng)
            size = map_path.stat().st_size
            out['map_bytes_per_template'][str(n)] = size / n
            print(f'N={n:7d}: synthetic {args.map_codec} map {size / 2 ** 20:.0f} MB '
                  f'({size / n:.0f} bytes/template) written in {time.perf_counter() - t0:.0f} s',
                  flush=True)
            for mode in modes:
                res = run_child(args, map_path, n, mode)
                if res is None:
                    continue
                out['by_search'].setdefault(mode, {})[str(n)] = res
                print(f'          {res["search"]:5s}: matching {res["matching_ms"]:7.2f} ms '
                      f'(lost: {res["matching_lost_ms"]:.2f}), end to end '
                      f'{res["end_to_end_ms"]:7.2f} ms '
                      f'({res["end_to_end_over_extraction"]:.2f}x the {res["extraction_ms"]:.1f} ms '
                      f'extraction in the same process, median of '
                      f'{len(res.get("end_to_end_over_extraction_rounds", [1]))} alternating '
                      f'rounds), matcher '
                      f'memory {res["matcher_memory_mb"]:7.1f} MB, peak RSS '
                      f'{res["peak_rss_mb"]:7.0f} MB, load {res["load_s"]:.1f} s'
                      + (f', {res["active_templates"]:.0f} templates scored a frame (lost: '
                         f'{res["active_templates_lost"]:.0f})'
                         if res.get('active_templates') else ''), flush=True)
                if res.get('verify_ms') is not None:
                    print(f'          verification: {res["verify_ms"]:.2f} ms a frame '
                          '(median, inside matching), '
                          f'{res["verification_bytes_per_template"]:.0f} bytes/template',
                          flush=True)
                if res.get('engine_ms_by_preset'):
                    print(f'          engine alone (best of {res.get("engine_rounds", 5)} '
                          'interleaved rounds): ' + ', '.join(
                              f'{k} {v:.2f} ms' for k, v in res['engine_ms_by_preset'].items())
                          + ''.join(f'; {args.preset} / {k} {v:.2f}x (median of the rounds)'
                                    for k, v in res.get('engine_ratio_median_by_preset',
                                                        {}).items()), flush=True)
            chosen = out['by_search'].get(_default_mode(args, n, cfg, modes), {}).get(str(n))
            if chosen:
                out['search_used'][str(n)] = chosen['search']
                for key in ('matching_ms', 'end_to_end_ms', 'peak_rss_mb', 'matcher_memory_mb',
                            'end_to_end_over_extraction'):
                    out.setdefault(key, {})[str(n)] = chosen[key]
                if chosen.get('engine_ms') is not None:
                    out['engine_ms'][str(n)] = chosen['engine_ms']
                for name, t in (chosen.get('engine_ms_by_preset') or {}).items():
                    out['engine_ms_by_preset'].setdefault(name, {})[str(n)] = t
                if chosen.get('contention'):
                    out['contention'] = chosen['contention']
                if chosen.get('verify_ms') is not None:
                    out.setdefault('verify_ms', {})[str(n)] = chosen['verify_ms']
                    out.setdefault('verification_bytes_per_template', {})[str(n)] = \
                        chosen['verification_bytes_per_template']
    if args.json:
        out.update(provenance())
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


def provenance() -> dict:
    """``command``, ``commit`` (with ``dirty``), ``date`` and ``machine`` of this run."""
    import sys
    from mpf_ros.tools.provenance import provenance as made_by
    return made_by('python -m mpf_ros ' + ' '.join(sys.argv[1:]))


def _default_mode(args, n, cfg, modes) -> str:
    """Which run's figures fill the top-level keys: what ``--search`` picks at this N."""
    from mpf_ros.core.sequence.fast import resolve_search
    if len(modes) == 1:
        return modes[0]
    return resolve_search('auto', n, cfg)


def write_synthetic_map(path: Path, n: int, ecfg, ex, codec: str, rng) -> None:
    """A map of ``n`` templates with random descriptors of the real shapes, written as
    ``build-map`` writes one (``codec``), generated directly in its stored form."""
    from mpf_ros.core.map.codec import StoredDescriptors
    from mpf_ros.core.map.store import DescriptorMap, TemplateStore
    channels = ex.backbone.channels if ex.backbone else 112
    grid = ex.backbone.grid if ex.backbone else (14, 14)
    stored = {}
    methods = ecfg.methods
    if 'sad' in methods:
        a = rng.integers(0, 256, (n, 2048), dtype=np.uint8)
        stored['sad'] = StoredDescriptors('sad', 'raw', {'': a}, a.shape)
    if 'hog' in methods:
        if codec == 'compact':
            stored['hog'] = StoredDescriptors('hog', 'q4', {
                'q4': rng.integers(0, 256, (n, 3078), dtype=np.uint8),
                'scale': (0.3 + 0.4 * rng.random(n)).astype(np.float32),
                'levels': ((np.arange(16) / 15.0) ** 2).astype(np.float32)}, (n, 6156))
        else:
            a = rng.random((n, 6156), dtype=np.float32) * 0.2
            stored['hog'] = StoredDescriptors('hog', 'raw', {'': a}, a.shape)
    if 'cnn' in methods:
        a = rng.random((n, 5 * channels), dtype=np.float32)
        if codec == 'compact':
            stored['cnn'] = StoredDescriptors('cnn', 'f16', {'f16': a.astype(np.float16)},
                                              a.shape)
        else:
            stored['cnn'] = StoredDescriptors('cnn', 'raw', {'': a}, a.shape)
        del a
    if 'cnnd' in methods:
        a = np.stack([rng.integers(0, grid[0], (n, channels)),
                      rng.integers(0, grid[1], (n, channels))], axis=2)
        enc = 'u8' if codec == 'compact' else 'raw'
        part = a.astype(np.uint8 if enc == 'u8' else np.int16)
        stored['cnnd'] = StoredDescriptors('cnnd', enc, {'u8' if enc == 'u8' else '': part},
                                           a.shape)
    cells = None
    if ex.cells:  # verification cells as build-map stores them: int8 codes in a map basis
        from mpf_ros.core.describe.cells import MAP_DIMS, Cells
        h, w = ex.cells_grid
        basis, _ = np.linalg.qr(rng.standard_normal((ex.backbone.cells_channels, MAP_DIMS)))
        cells = Cells(rng.integers(-127, 128, (n, h * w, MAP_DIMS), dtype=np.int8), (h, w),
                      ecfg.verify_block, basis.astype(np.float32))
    store = TemplateStore(extractor=ecfg, network=ex.network_identity(),
                          descriptors=DescriptorMap(stored), names=[f's{i}' for i in range(n)],
                          timestamps=np.arange(n, dtype=np.float64), source='bench (synthetic)',
                          frame_size=(640, 480), codec=codec, verification=cells)
    store.save(path, codec=codec)


def run_child(args, map_path: Path, n: int, mode: str) -> dict | None:
    """Time one map size and search in a fresh process (its peak RSS is its own)."""
    import subprocess
    import sys
    result = Path(str(map_path) + f'.{mode}.json')
    cmd = [sys.executable, '-m', 'mpf_ros', 'bench', '--child-map', str(map_path),
           '--child-search', mode, '--child-json', str(result), '--n', str(n),
           '--methods', ','.join(args.methods) if not isinstance(args.methods, str)
           else args.methods, '--preset', args.preset, '--compare', args.compare,
           '--hog-storage', args.hog_storage, '--repeat', str(args.repeat),
           '--threads', str(args.threads), '--contention', str(args.contention)]
    if args.fusion:
        cmd += ['--fusion', args.fusion]
    if args.image:
        cmd += ['--image', str(args.image)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0 or not result.is_file():
        print(f'          {mode}: failed (exit {proc.returncode}): {proc.stderr[-2000:]}',
              flush=True)
        return None
    return json.loads(result.read_text())


def child(args) -> int:
    """One map size and search (``run_child``): load the map as the node does, match."""
    from mpf_ros.core.localizer import Localizer
    from mpf_ros.core.map.store import TemplateStore
    rng = np.random.default_rng(1)
    ecfg, cfg, ex, frame = _setup(args, rng)
    ex.extract(frame)
    base = _rss_mb()
    t0 = time.perf_counter()
    store = TemplateStore.load(Path(args.child_map))
    loc = Localizer(store, cfg, extractor=ex, hog_storage=args.hog_storage,
                    search=args.child_search, check_frame_aspect=False)
    load_s = time.perf_counter() - t0
    mem = _rss_mb() - base
    n = store.n_templates
    channels = ex.backbone.channels if ex.backbone else 112
    grid = ex.backbone.grid if ex.backbone else (14, 14)
    queries = [_synthetic_query(channels, grid, rng) for _ in range(4)]
    route = route_queries(store, rng)
    active = []

    verify_ms = []

    def match(i=[0]):
        """A robot on its route: query k is template start + k with sensor noise."""
        loc.process_descriptors(route[i[0] % len(route)])
        i[0] += 1
        if loc.fast is not None:
            active.append(loc.fast.last_active)
        if loc.verifier is not None:
            verify_ms.append(loc.timing['verify_ms'])

    def match_lost(i=[0]):
        """A robot off the map: random queries, no template close."""
        loc.process_descriptors(queries[i[0] % 4])
        i[0] += 1

    r = args.repeat
    # the exact path's cost grows with N (fewer repeats at large N); the fast path's does not
    reps = r if loc.fast is not None else max(10, min(r, int(4e5 // n) + 5))
    loc.reset()
    for _ in range(cfg.s_max + 1):
        match()
    t_match = _time(match, reps, warmup=0)
    active_route = float(np.mean(active)) if active else None

    def e2e():
        """Extraction of the real frame (its cost does not depend on what it shows), then
        matching the next frame of the route."""
        ex.extract(frame)
        match()
    # end to end and extraction alone in alternating short blocks, the ratio taken per
    # round: a burst of host noise then lands on both sides of one ratio instead of
    # inflating one block of a sequential pair (the median round is reported)
    per = max(3, reps // 10)
    rounds = []
    ex.extract(frame)
    match()
    for _ in range(max(5, (reps // 2) // per)):
        a = _time(e2e, per, warmup=0)
        b = _time(lambda: ex.extract(frame), per, warmup=0)
        rounds.append((a, b, a / b))
    rounds.sort(key=lambda r: r[2])
    t_e2e, t_ext, ratio = rounds[len(rounds) // 2]
    loc.reset()
    active.clear()
    for _ in range(cfg.s_max + 1):
        match_lost()
    t_lost = _time(match_lost, reps, warmup=0)
    if loc.fast is not None:
        active.append(loc.fast.last_active)
    res = {'search': loc.search, 'n': n, 'matching_ms': t_match, 'end_to_end_ms': t_e2e,
           'extraction_ms': t_ext, 'end_to_end_over_extraction': ratio,
           'end_to_end_over_extraction_rounds': [r[2] for r in rounds],
           'matching_lost_ms': t_lost, 'matcher_memory_mb': mem, 'load_s': load_s,
           'active_templates': active_route,
           'verification': loc.verification(),
           'verify_ms': float(np.median(verify_ms)) if verify_ms else None,
           'verification_bytes_per_template': None if store.verification is None else
           store.verification.nbytes_per_image,
           'active_templates_lost': float(np.mean(active)) if active else None}
    if args.contention:
        res['contention'] = contention(e2e, args.contention, max(3, reps // 2))
    if loc.search == 'exact' and n <= ENGINE_TIMING_UP_TO:
        # The engine alone (normalisation, fusion, Viterbi, quality) on precomputed distances,
        # for this preset and the paper preset in turn (interleaved rounds, best round each):
        # the one part of a frame where presets differ, timed so that host noise hits both.
        dists = [loc.distances(q) for q in queries]
        from mpf_ros.core.sequence.motion import ViewChange
        local = ViewChange(store.descriptors['sad'], spans=EngineConfig().v_max).map_steps \
            if 'sad' in store.descriptors else None
        engines = {name: MPFEngine(n, engine_config_from_preset(
            name, methods=args.methods, fusion=args.fusion), local) for name in dict.fromkeys(
                ['paper', *args.compare.split(','), args.preset]) if name}
        rounds = {name: [] for name in engines}
        for r in range(ENGINE_ROUNDS):
            for name, eng in engines.items():
                def engine_only(i=[0], eng=eng):
                    # view changes of 1.2 and 0.2 map steps in turn, so that every part of
                    # the robust preset's view-change cue runs: the stationary states'
                    # charge, evidence by view change, the moving states' charge at a still
                    # view (no-ops in the presets that do not use the cue)
                    eng.step(dists[i[0] % 4], (1.2, 0.2)[i[0] % 2])
                    i[0] += 1
                rounds[name].append(_time(engine_only, reps, warmup=cfg.s_max if r == 0 else 2))
        best = {name: min(v) for name, v in rounds.items()}
        res['engine_ms'] = best[args.preset]
        res['engine_ms_by_preset'] = best
        res['engine_rounds'] = ENGINE_ROUNDS
        # the preset against each other one, round by round (both timed within seconds of
        # each other, so a burst of host noise lands on both sides of most ratios)
        res['engine_ratio_median_by_preset'] = {
            name: float(np.median(np.array(rounds[args.preset]) / np.array(v)))
            for name, v in rounds.items() if name != args.preset}
    res['peak_rss_mb'] = _peak_rss_mb()
    Path(args.child_json).write_text(json.dumps(res))
    return 0


#: Interleaved rounds of the engine-alone timing (each preset once a round).
ENGINE_ROUNDS = 15

#: The engine alone is timed per preset up to this map size (it needs every distance).
ENGINE_TIMING_UP_TO = 100000


def route_queries(store, rng, length: int = 64) -> list[dict]:
    """``length`` consecutive templates of the map as queries, each with sensor noise: the
    descriptors of a robot driving along its route (synthetic maps have no other structure)."""
    start = int(rng.integers(0, max(1, store.n_templates - length)))
    rows = np.arange(start, min(store.n_templates, start + length))
    out = []
    cells = store.verification
    for k in rows:
        q = {}
        if cells is not None:  # the template's own cells, with noise
            c = cells.channel_rows(int(k))
            c = c + 0.1 * rng.standard_normal(c.shape).astype(np.float32)
            q['cells'] = c / np.linalg.norm(c, axis=1, keepdims=True)
        for m in store.methods:
            a = store.stored(m).rows(np.array([k]))[0]
            if m == 'sad':
                q[m] = np.clip(a.astype(np.int16) + rng.integers(-12, 13, a.shape), 0,
                               255).astype(np.uint8)
            elif m == 'cnnd':
                q[m] = a.copy()
            else:
                q[m] = (a * (1.0 + 0.1 * rng.standard_normal(a.shape))).astype(np.float32)
        out.append(q)
    return out


def _synthetic_query(channels: int, grid, rng) -> dict:
    return {'sad': rng.integers(0, 256, 2048, dtype=np.uint8),
            'hog': rng.random(6156, dtype=np.float32) * 0.2,
            'cnn': rng.random(5 * channels, dtype=np.float32),
            'cnnd': np.stack([rng.integers(0, grid[0], channels),
                              rng.integers(0, grid[1], channels)], axis=1).astype(np.int16)}


def extraction_by_backend(ecfg, frame, grey, repeat: int, rounds: int = 5) -> dict:
    """``{runtime: {sad, hog, cnn_forward, all_four}}`` ms for every runtime of the bundled
    CNN that is installed, timed in alternating rounds (the median of each), so that the
    host's noise hits every runtime alike; SAD and HOG with their resizing, as in
    ``extraction_ms``. HOG's formula path (``hog_by_formula``: the same descriptor with the
    gradients by arctan2, what the uint8 table replaced) is timed beside it."""
    from mpf_ros.core.describe import runtime
    extractors = {}
    for name in ('torch', 'onnxruntime', 'openvino'):
        if not runtime.installed(name):
            continue
        ex = FeatureExtractor(dataclasses.replace(
            ecfg, cnn=dataclasses.replace(ecfg.cnn, runtime=name)))
        if getattr(ex.backbone, 'runtime', None) == name:  # not a fall-back to torch
            extractors[name] = ex
    per = max(3, repeat // rounds)
    samples = {name: collections.defaultdict(list) for name in extractors}
    for _ in range(rounds):
        for name, ex in extractors.items():
            got = samples[name]
            got['sad'].append(_time(lambda: sad_descriptor(
                resize(grey, 64, 32, ecfg.resize), ecfg.sad), per))
            got['hog'].append(_time(lambda: hog_descriptor(
                resize(grey, 640, 320, ecfg.resize), ecfg.hog), per))
            # the float path: the same descriptor by arctan2, what the uint8 table replaced
            got['hog_by_formula'].append(_time(lambda: hog_descriptor(
                resize(grey, 640, 320, ecfg.resize).astype(np.float32) * np.float32(1 / 255),
                ecfg.hog), per))
            got['cnn_forward'].append(_time(lambda: ex.backbone.feature_map(frame), per))
            got['all_four'].append(_time(lambda: ex.extract(frame), per))
    return {name: {k: float(np.median(v)) for k, v in got.items()}
            for name, got in samples.items()}


def contention(step, busy: int, reps: int, rounds: int = 3, label: str = 'end to end',
               key: str = 'end_to_end') -> dict:
    """Time of ``step`` alone and beside ``busy`` processes that each keep a core busy, in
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
    print(f'contention: {label} {alone:.2f} ms alone, {loaded:.2f} ms beside {busy} busy '
          f'process(es): {loaded / alone:.2f}x', flush=True)
    return {'busy_processes': busy, f'{key}_ms_alone': alone, f'{key}_ms_busy': loaded,
            'ratio': loaded / alone}


def add_arguments(p) -> None:
    p.add_argument('--n', type=int, nargs='+', default=[1000, 4000, 20000, 100000],
                   help='map sizes to time')
    p.add_argument('--methods', default='sad,hog,cnn,cnnd')
    p.add_argument('--fusion', choices=['none', 'mpf', 'mpf-code', 'weighted'],
                   help="default: the preset's")
    p.add_argument('--preset', default='robust', help='engine preset (robust, paper, '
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
    p.add_argument('--search', choices=['exact', 'fast', 'auto', 'both'], default='both',
                   help='which matching to time per map size: both (default; the top-level '
                   "figures are then auto's choice: exact below 30000 templates, fast from "
                   'there), exact, fast or auto')
    p.add_argument('--map-codec', choices=['compact', 'lossless'], default='compact',
                   help="how the synthetic map is stored (build-map's default: compact)")
    p.add_argument('--workdir', type=Path, help='folder for the synthetic maps (default: the '
                   'system temp folder; 1 000 000 templates take 7.5 GB)')
    p.add_argument('--child-map', help=argparse.SUPPRESS)
    p.add_argument('--child-search', help=argparse.SUPPRESS)
    p.add_argument('--child-json', help=argparse.SUPPRESS)
    p.add_argument('--contention', type=int, default=0, metavar='N', help='also time end to '
                   'end at the first map size beside N processes that each keep a core busy, '
                   'alternating with runs alone, and print both')

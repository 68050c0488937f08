"""The fast path for large maps: ``core/sequence/fast.py`` against the exact path."""

from __future__ import annotations

import numpy as np
import pytest

from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.core.errors import ConfigError
from mpf_ros.core.sequence.fast import AUTO_FROM, FAR, HUBS, FastEngine, resolve_search
from mpf_ros.core.eval.metrics import GroundTruth
from mpf_ros.core.map.store import TemplateStore
from mpf_ros.tools.evaluate import report, run_on_descriptors


def _run(ref, query, preset, search, **options):
    cfg = engine_config_from_preset(preset)
    return run_on_descriptors(ref, query, cfg, search=search, fast_options=options).results


@pytest.mark.slow
@pytest.mark.parametrize('preset', ['paper', 'robust'])
def test_fast_path_covering_the_map_is_the_exact_path(demo_stores, preset):
    """With every template in the set every frame nothing is estimated: the answers are the
    exact path's up to the fast path's int8 rows (HOG and CNN: cosine within about 1e-3)."""
    ref, query = demo_stores
    n = ref.n_templates
    exact = _run(ref, query, preset, 'exact')[:80]
    fast = _run(ref, query, preset, 'fast', candidates=n, sample=n, beam=n)[:80]
    same = [a.template == b.template for a, b in zip(fast, exact)]
    assert np.mean(same) >= 0.95
    assert all(abs(a.template - b.template) <= 2 for a, b in zip(fast, exact))
    conf = [(a.confidence, b.confidence) for a, b, s in zip(fast, exact, same)
            if s and b.localized]
    assert np.allclose(*zip(*conf), atol=0.02)
    # the acceptance waits for the same evidence on both paths (robust: 10 frames)
    first = [next(i for i, r in enumerate(res) if r.accepted) for res in (exact, fast)]
    assert first[0] == first[1] and (preset == 'paper' or first[0] >= 9)


@pytest.mark.slow
@pytest.mark.parametrize('preset', ['paper', 'robust'])
def test_fast_path_scoring_a_quarter_of_the_map_keeps_the_accuracy(demo_route, demo_stores,
                                                                   preset):
    """Each frame scores about 60 of the 240 templates (16 from the coarse index, a sample
    of 24 and the successors of the 4 best): R@1 and AUC within 0.03 of the exact path."""
    ref, query = demo_stores
    gt = GroundTruth(demo_route.ground_truth)
    score = 'confidence' if preset == 'robust' else 'quality'
    exact = report(_run(ref, query, preset, 'exact'), gt, 'standard', score)
    fast = report(_run(ref, query, preset, 'fast', candidates=16, sample=24, beam=4,
                       wide_candidates=32), gt,
                  'standard', score)
    assert fast['recall_at_1'] >= exact['recall_at_1'] - 0.03
    assert fast['auc'] >= exact['auc'] - 0.03
    assert fast['recall_at_1'] >= 0.8


def test_fast_path_scores_few_templates_and_tracks_the_route(demo_route, demo_stores):
    ref, query = demo_stores
    cfg = engine_config_from_preset('robust')
    eng = FastEngine(ref, cfg, candidates=16, sample=24, beam=4, wide_candidates=32)
    hits = []
    for i in range(query.n_templates):
        r = eng.step({m: query.descriptors[m][i] for m in cfg.methods})
        # candidates (more while unsure) + sample + the beam's successors + the farthest per
        # method + hubs
        assert eng.last_active <= 32 + 24 + 4 * 7 + FAR * 4 + HUBS
        if r.localized and i > 30:
            hits.append(r.template in demo_route.ground_truth[i])
    assert np.mean(hits) >= 0.85


@pytest.mark.slow
def test_template_statistics_from_the_coarse_similarities_follow_the_exact_path(
        demo_stores):
    """Template standardisation on the fast path estimates each template's mean over all
    frames from the few frames it is scored in; the coarse similarity, known for every
    template every frame, corrects that estimate (a control variate). Sampling 24 of 240
    templates a frame, the standardised distances of the methods with a coarse index are
    closer to the exact path's with the correction than without it; CNN-D (no coarse
    index) is not changed."""
    from mpf_ros.core.localizer import Localizer
    ref, query = demo_stores
    cfg = engine_config_from_preset('robust')
    frames = [{m: query.descriptors[m][i] for m in cfg.methods}
              for i in range(query.n_templates)]

    exact, loc = {}, Localizer(ref, cfg, load_extractor=False, search='exact')
    inner = loc.engine.standardise_templates

    def record_exact(i, d):
        z = inner(i, d)
        exact[loc.engine.frames_seen, i] = z.copy()
        return z
    loc.engine.standardise_templates = record_exact
    for f in frames:
        loc.process_descriptors(f)

    def error(control_variate):
        eng = FastEngine(ref, cfg, candidates=16, sample=24, beam=4, wide_candidates=16,
                         control_variate=control_variate)
        inner_fast, err = eng.standardise, {m: [] for m in cfg.methods}

        def record(i, d, idx, in_sample, steady):
            z = inner_fast(i, d, idx, in_sample, steady)
            if eng.frame >= 30:
                err[cfg.methods[i]].append(
                    np.abs(z - exact[eng.frame, i][idx]).mean())
            return z
        eng.standardise = record
        for f in frames:
            eng.step(f)
        return {m: float(np.mean(v)) for m, v in err.items()}

    plain, corrected = error(False), error(True)
    for m in ('sad', 'hog', 'cnn'):
        assert corrected[m] < 0.97 * plain[m], (m, plain, corrected)
    assert corrected['cnnd'] == pytest.approx(plain['cnnd'], rel=0.02)
    with pytest.raises(ConfigError, match='control_variate'):
        FastEngine(ref, cfg, control_variate='yes')


def _variance_run(ref, spread: float, frames: int = 300, seed: int = 0):
    """Drive the fast path's template standardisation with synthetic distances: a frame
    level m_t that moves (lighting, weather) and templates that follow it with slopes in
    [1 - spread, 1 + spread] plus their own noise; 24 of the 240 templates sampled a frame.
    Returns the fast path's variance of every template over the frames divided by the true
    one, the slopes, and the engine."""
    cfg = engine_config_from_preset('robust')
    n = ref.n_templates
    rng = np.random.default_rng(seed)
    level = 1.0 + 0.2 * rng.standard_normal(frames)
    offset = rng.uniform(0.0, 0.3, n)
    slope = rng.uniform(1.0 - spread, 1.0 + spread, n)
    dist = offset + slope * level[:, None] + 0.05 * rng.standard_normal((frames, n))
    eng = FastEngine(ref, cfg, candidates=16, sample=24, beam=4, wide_candidates=16)
    for t in range(frames):
        eng.frame = t
        idx = np.sort(rng.choice(n, 24, replace=False))
        every = np.ones(24, bool)
        eng.standardise(0, dist[t, idx], idx, every, every)
    ratio = eng.template_variance(0, np.arange(n)) / dist.var(axis=0)
    return ratio, slope, eng


@pytest.mark.slow
def test_template_variance_follows_the_exact_path_when_the_frame_level_moves(demo_stores):
    """A template's variance over the frames, from the few frames it was sampled in: right
    for templates that follow the frame level and for those that do not (the frame means'
    variance over all frames against a covariance from the visits made it 2-6x too large
    on Nordland, 3x here), and the pooled variance lends a template more when the
    templates' variances are alike than when they differ (empirical Bayes)."""
    ref, _ = demo_stores
    alike, _, eng_alike = _variance_run(ref, spread=0.1)
    differ, slope, eng_differ = _variance_run(ref, spread=1.0)
    for ratio in (alike, differ):
        assert 0.85 < np.median(ratio) < 1.15, np.quantile(ratio, [0.1, 0.5, 0.9])
        assert np.mean(np.abs(ratio - 1.0) < 0.25) > 0.5
    # templates whose distances hardly follow the frame level vary 20x less than the rest
    for lo, hi in ((0.0, 0.5), (0.5, 1.5), (1.5, 2.0)):
        part = (slope >= lo) & (slope < hi)
        assert 0.7 < np.median(differ[part]) < 1.4, (lo, hi, np.median(differ[part]))
    assert np.mean(np.abs(alike - 1.0) < 0.25) > 0.9
    assert eng_alike.prior_visits(0) > 3 * eng_differ.prior_visits(0)


def test_fast_check_seed_flag(capsys):
    """``experiments.fast_check --seed N`` reruns the fast path with another random sample; a
    negative or non-integer seed is refused with the reason."""
    from experiments import fast_check
    from experiments.harness import parser as harness_parser
    parser = harness_parser('fast_check', fast_check.add_arguments, '')
    assert parser.parse_args(['--seed', '3']).seed == 3
    assert parser.parse_args([]).seed == 0
    for bad in ('-1', 'x'):
        with pytest.raises(SystemExit):
            parser.parse_args(['--seed', bad])
        assert 'expected a whole number >= 0' in capsys.readouterr().err


@pytest.mark.parametrize('preset', ['paper', 'robust'])
def test_fast_path_widens_its_candidates_while_unsure(demo_stores, preset, monkeypatch):
    """Robust preset: while the previous frame's confidence is below 0.5 (a lost robot, or
    no match yet) the coarse indices give ``wide_candidates`` templates instead of
    ``candidates``, a superset of the usual set; the paper preset's window model has no
    calibrated confidence and keeps ``candidates``. (The ends of the ranges, which do not
    depend on the confidence, are left out here: on the small demo map they overlap the
    wide candidates.)"""
    from mpf_ros.core.sequence import fast
    monkeypatch.setattr(fast, 'EXTREMES', 0)
    ref, query = demo_stores
    cfg = engine_config_from_preset(preset)
    eng = FastEngine(ref, cfg, candidates=8, sample=8, beam=4, wide_candidates=96)
    desc = {m: query.descriptors[m][100] for m in cfg.methods}
    q = eng.rows.prepare(desc)
    eng.last_confidence = 0.9
    sure = set(eng.active_set(q, desc)[0])
    eng.last_confidence = 0.2
    unsure = set(eng.active_set(q, desc)[0])
    if preset == 'paper':
        assert unsure == sure
    else:
        assert sure < unsure and len(unsure) >= len(sure) + 40
    eng.reset()  # nothing matched yet: unsure
    assert eng.last_confidence < 0.5
    with pytest.raises(ConfigError, match='wide_candidates'):
        FastEngine(ref, cfg, wide_candidates=0)


@pytest.mark.slow
def test_fast_path_on_a_memory_mapped_compact_map(tmp_path, demo_stores):
    ref, query = demo_stores
    ref.save(tmp_path / 'map.npz', codec='compact')
    mapped = TemplateStore.load(tmp_path / 'map.npz', mmap=True)
    inmem = TemplateStore.load(tmp_path / 'map.npz', mmap=False)
    a = _run(mapped, query, 'robust', 'fast', candidates=16, sample=24, beam=4)
    b = _run(inmem, query, 'robust', 'fast', candidates=16, sample=24, beam=4)
    assert [r.template for r in a] == [r.template for r in b]


def test_search_choice_and_bad_values():
    cfg = engine_config_from_preset('robust')
    assert resolve_search('auto', AUTO_FROM - 1, cfg) == 'exact'
    assert resolve_search('auto', AUTO_FROM, cfg) == 'fast'
    assert resolve_search('exact', 10 ** 6, cfg) == 'exact'
    with pytest.raises(ConfigError, match='search'):
        resolve_search('fastest', 10, cfg)


def test_bad_fast_path_sizes_are_refused(demo_stores):
    ref, _ = demo_stores
    with pytest.raises(ConfigError, match='candidates'):
        FastEngine(ref, engine_config_from_preset('robust'), candidates=0)
    with pytest.raises(ConfigError, match='contrast_window'):
        FastEngine(ref, engine_config_from_preset('paper', contrast_window=10))
    with pytest.raises(ConfigError, match='one_product'):
        FastEngine(ref, engine_config_from_preset('robust'), one_product='yes')


@pytest.mark.slow
def test_evaluate_cli_fast_path_flags(tmp_path, demo_stores):
    """``evaluate --search fast --candidates ...`` runs, says what it used, and refuses a
    size below 1 with the reason."""
    import json
    import subprocess
    import sys
    ref, query = demo_stores
    ref.save(tmp_path / 'ref.npz')
    query.save(tmp_path / 'query.npz')
    cmd = [sys.executable, '-m', 'mpf_ros', 'evaluate', '--reference', str(tmp_path / 'ref.npz'),
           '--query', str(tmp_path / 'query.npz'), '--tolerance', '3', '--preset', 'robust',
           '--search', 'fast', '--candidates', '16', '--sample', '24', '--beam', '4',
           '--map-codec', 'compact', '--json', str(tmp_path / 'out.json')]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    out = json.loads((tmp_path / 'out.json').read_text())
    assert out['search'] == 'fast' and out['map_codec'] == 'compact'
    assert out['fast_options'] == {'candidates': 16, 'sample': 24, 'beam': 4}
    bad = subprocess.run(cmd[:-2] + ['--candidates', '0'], capture_output=True, text=True,
                         timeout=600)
    assert bad.returncode != 0 and 'expected an integer >= 1' in bad.stderr


@pytest.mark.parametrize('step_cost', [None, -0.5 * np.abs(np.arange(6) - 1.0)])
def test_sparse_viterbi_over_full_columns_is_hmm_viterbi(step_cost):
    """Columns that list every template are the dense problem: same path, same scores
    (ties included: rounded emissions make many)."""
    from mpf_ros.core.sequence.sparse import SparseColumn, sparse_viterbi
    from mpf_ros.core.sequence.hmm import viterbi
    rng = np.random.default_rng(11)
    n, tau = 120, 20
    em = np.round(np.log(rng.uniform(0.001, 1.0, (tau, n))) * 2) / 2
    cols = [SparseColumn(np.arange(n), em[t].copy(), -1.0, n) for t in range(tau)]
    path, scores = sparse_viterbi(cols, 5, 0.001, step_cost)
    ref_path, ref_scores = viterbi(em, 5, 0.001, step_cost=step_cost)
    assert np.array_equal(path, ref_path)
    assert np.allclose(scores[-1].values, ref_scores[-1])


def test_sparse_column_lookups():
    from mpf_ros.core.sequence.sparse import SparseColumn
    col = SparseColumn(np.array([2, 5, 9]), np.array([-1.0, -2.0, -3.0]), -7.0, 12)
    ks = np.arange(12)
    assert np.array_equal(col.at_many(ks), [col.at(int(k)) for k in ks])
    assert col.at_many(np.array([5, 9, 0])).tolist() == [-2.0, -3.0, -7.0]


def _steps(eng, query, frames=60):
    out = []
    for i in range(frames):
        r = eng.step({m: query.descriptors[m][i] for m in eng.methods})
        out.append((r.template, r.quality, r.confidence, r.accepted))
    return out


def _same(a, b):
    return all(x == y or (x != x and y != y) for u, v in zip(a, b) for x, y in zip(u, v))


@pytest.mark.slow
def test_fast_index_cache_gives_the_same_answers_and_survives_damage(tmp_path, demo_stores):
    """The index a FastEngine derives from a map, cached by the map's checksums: a second
    engine on the same map loads it instead of passing over the map, and answers frame by
    frame as an engine without the cache; a damaged entry is refused by its checksum and
    rebuilt; a changed map gets an entry of its own; a folder that cannot be written only
    costs the cache."""
    from mpf_ros.core.map import fast_cache
    ref, query = demo_stores
    ref.save(tmp_path / 'map.npz')
    store = TemplateStore.load(tmp_path / 'map.npz')
    assert len(store.content_id) == 64 and ref.content_id == ''
    cfg = engine_config_from_preset('robust')
    sizes = dict(candidates=16, sample=24, beam=4)
    cache = tmp_path / 'cache'
    plain = _steps(FastEngine(store, cfg, **sizes), query)
    first = FastEngine(store, cfg, cache_dir=cache, **sizes)
    assert first.cache_status.startswith('built') and 'cached in' in first.cache_status
    entries = [p for p in cache.iterdir() if not p.name.startswith('.')]
    assert len(entries) == 1 and (entries[0] / 'manifest.json').is_file()
    second = FastEngine(store, cfg, cache_dir=cache, **sizes)
    assert second.cache_status.startswith('loaded')
    assert _same(_steps(first, query), plain) and _same(_steps(second, query), plain)
    # damage one array of the entry: refused by its checksum, rebuilt, rewritten
    victim = next(entries[0].glob('coarse.*.codes.npy'))
    data = bytearray(victim.read_bytes())
    data[-5] ^= 0xFF
    victim.write_bytes(bytes(data))
    third = FastEngine(store, cfg, cache_dir=cache, **sizes)
    assert 'ignored' in third.cache_status and 'checksum' in third.cache_status
    assert 'cached in' in third.cache_status
    assert _same(_steps(third, query), plain)
    assert FastEngine(store, cfg, cache_dir=cache, **sizes).cache_status.startswith('loaded')
    # a map changed in one template: its own entry, never the old one
    changed = ref.subset(slice(None))
    changed.descriptors['sad'][3] = 255 - changed.descriptors['sad'][3]
    changed.save(tmp_path / 'changed.npz')
    other = TemplateStore.load(tmp_path / 'changed.npz')
    assert other.content_id != store.content_id
    assert FastEngine(other, cfg, cache_dir=cache, **sizes).cache_status.startswith('built')
    assert len([p for p in cache.iterdir() if not p.name.startswith('.')]) == 2
    # a cache folder that cannot be made (a file is in the way): built, not cached, same
    blocker = tmp_path / 'file'
    blocker.write_text('x')
    eng = FastEngine(store, cfg, cache_dir=blocker / 'sub', **sizes)
    assert 'not cached' in eng.cache_status and _same(_steps(eng, query), plain)
    # a map built in memory has no content id: never cached
    assert 'not cached' in FastEngine(ref, cfg, cache_dir=cache, **sizes).cache_status
    assert fast_cache.cache_key(ref, cfg.methods, 64) is None


def test_fast_index_cache_keeps_the_most_recently_used_entries(tmp_path):
    """A folder holds at most KEEP_ENTRIES entries, the most recently used (a load counts
    as a use), and loses half-written ones a dead process left."""
    import os
    import time
    from mpf_ros.core.map import fast_cache
    folder = tmp_path / 'c'
    a = {'x': np.arange(5)}
    for i, key in enumerate(['k0', 'k1', 'k2']):
        assert fast_cache.save(folder, key, a)[0]
        os.utime(folder / key / 'manifest.json', (time.time() - 100 + i, time.time() - 100 + i))
    assert fast_cache.load(folder, 'k0')[0] is not None  # k0 used now: the newest
    stale = folder / '.k9.abc'
    stale.mkdir()
    old = time.time() - fast_cache.STALE_TMP_S - 10
    os.utime(stale, (old, old))
    assert fast_cache.save(folder, 'k3', a)[0]
    left = sorted(p.name for p in folder.iterdir())
    # k1, the least recently used of four, and the stale half-written folder are gone
    assert fast_cache.KEEP_ENTRIES == 3 and left == ['k0', 'k2', 'k3']
    assert np.array_equal(fast_cache.load(folder, 'k3')[0]['x'], a['x'])


def test_fast_path_holds_the_ends_of_each_methods_range(demo_stores, monkeypatch):
    """Eq. 2 scales each method's distances by their maximum over all N templates (and the
    minimum, each method's own best, also picks the method the fusion rule drops): with a
    sample and candidates far smaller than the map, the active set still holds the
    template farthest from the frame for SAD, HOG and the CNN, and CNN-D's nearest, in most
    frames (the coarse indices' ends, ``EXTREMES``); without them it does far less often."""
    from mpf_ros.core.sequence import fast
    ref, query = demo_stores
    cfg = engine_config_from_preset('paper')
    everything = np.arange(ref.n_templates)

    def held(extremes: int) -> dict:
        monkeypatch.setattr(fast, 'EXTREMES', extremes)
        eng = FastEngine(ref, cfg, candidates=8, sample=8, beam=4)
        hits = {'sad': 0, 'hog': 0, 'cnn': 0, 'cnnd near': 0}
        frames = range(0, query.n_templates, 3)
        for i in frames:
            desc = {m: query.descriptors[m][i] for m in cfg.methods}
            q = eng.rows.prepare(desc)
            idx = set(eng.active_set(q, desc)[0].tolist())
            full = eng.rows.distances(q, everything)
            for m in ('sad', 'hog', 'cnn'):
                hits[m] += int(np.argmax(full[m])) in idx
            hits['cnnd near'] += int(np.argmin(full['cnnd'])) in idx
            eng.frame += 1  # the next block of the sample
        return {k: v / len(frames) for k, v in hits.items()}

    with_ends, without = held(16), held(0)
    # measured on the demo route: 0.79-1.0 of the frames with the ends, 0.02-0.09 for the
    # farthest without them (CNN-D's nearest: 0.98 against 0.86, its best template is often
    # among the other methods' candidates)
    for k in ('sad', 'hog', 'cnn', 'cnnd near'):
        assert with_ends[k] >= 0.7, (k, with_ends, without)
        assert with_ends[k] > without[k] + (0.5 if k != 'cnnd near' else 0.05), \
            (k, with_ends, without)


def test_top_k_selection_is_torch_topk():
    """``top_k``'s threshold shortcut selects the same rows as a full selection, largest and
    smallest, on rows large enough to take it, on tied values (where the threshold passes
    too many rows or the shortcut falls back) and on small rows."""
    import torch

    from mpf_ros.core.map.fast_index import top_k, top_rows
    rng = np.random.default_rng(3)
    rows = [rng.standard_normal(100_000).astype(np.float32),
            np.round(rng.standard_normal(50_000), 1).astype(np.float32),  # many ties
            rng.standard_normal(300).astype(np.float32)]
    for x in rows:
        t = torch.from_numpy(x)
        for k in (1, 16, 64, 1024):
            for largest in (True, False):
                got = top_k(t, k, largest)
                assert got.shape == (min(k, x.shape[0]),) and np.unique(got).shape == got.shape
                want = torch.topk(t, min(k, x.shape[0]), largest=largest).values.numpy()
                # the same values (ties may pick other rows of the same value)
                assert np.array_equal(np.sort(x[got]), np.sort(want))
    table = torch.from_numpy(np.stack([rows[0], -rows[0]]))
    both = top_rows(table, 16)
    assert set(both[:16]) == set(top_k(table[0], 16)) and set(both[16:]) == set(
        top_k(table[0], 16, largest=False))


def test_int8_products_agree_whichever_kernel_is_timed_faster(demo_stores, monkeypatch):
    """The int8 product of candidate rows and a query (HOG, CNN) gives the same distances
    with torch's int8 matrix product and with float blocks (whichever this CPU runs faster
    is used: both multiply the same quantised query)."""
    import torch

    from mpf_ros.core.map import fast_index
    ref = demo_stores[0]
    eng = FastEngine(ref, engine_config_from_preset('paper'))
    rows = eng.rows
    rng = np.random.default_rng(5)
    codes = torch.from_numpy(rng.integers(-127, 128, (300, 560), dtype=np.int8))
    q = rng.standard_normal(560).astype(np.float32)
    out = {}
    for choice in (True, False):
        monkeypatch.setattr(fast_index.Rows, 'INT8_KERNEL', {560: choice})
        out[choice] = rows.int8_dot(codes, q)
    want = codes.numpy().astype(np.float64) @ (np.rint(q / (np.abs(q).max() / 127.0)) *
                                                (np.abs(q).max() / 127.0))
    for got in out.values():
        assert np.allclose(got, want, rtol=1e-5, atol=1e-3)
    monkeypatch.setattr(fast_index.Rows, 'INT8_KERNEL', {})
    rows.int8_dot(codes, q)
    assert fast_index.Rows.INT8_KERNEL.get(560) in (True, False)  # timed once, remembered


def test_one_product_ranks_as_each_coarse_index_alone(demo_stores):
    """``Ranking`` multiplies every coarse index's int8 rows in one product against a
    block-diagonal query: each index's scores are its own product's (``CoarseIndex.scores``)
    to within the query's quantisation step, so its nearest templates are the same ones, and
    an index without a feature this frame (no HOG) gives None and leaves the others alone."""
    from mpf_ros.core.map.fast_index import CoarseIndex, Ranking, top_k
    ref, query = demo_stores
    eng = FastEngine(ref, engine_config_from_preset('robust'))
    methods = [c.method for c in eng.ranking.indices]
    assert methods == ['cnn', 'hog', 'sad', 'cnnd']

    def indices():
        return [CoarseIndex(ref, eng.rows, m) for m in methods]
    alone, fused = Ranking(indices(), one_product=False).indices, Ranking(indices())
    assert all(c.codes8 is None for c in fused.indices)  # handed over, not kept twice
    with pytest.raises(RuntimeError, match='Ranking'):
        fused.indices[0].scores(np.ones(fused.indices[0].axes.shape[1], np.float32))
    for i in (0, 40, 120):
        desc = {m: query.descriptors[m][i] for m in eng.methods}
        q = eng.rows.prepare(desc)
        feats = [c.query_feature(q, desc) for c in alone]
        got = fused.scores(feats)
        for c, f, x in zip(alone, feats, got):
            want = c.scores(f).numpy()
            x = x.numpy()
            spread = float(want.max() - want.min())
            assert np.abs(x - want).max() <= 0.03 * spread, c.method
            overlap = np.intersect1d(top_k(x, 16), top_k(want, 16)).shape[0]
            assert overlap >= 14, (c.method, overlap)
        none_hog = fused.scores([f if m != 'hog' else None for m, f in zip(methods, feats)])
        assert none_hog[1] is None
        for r in (0, 2, 3):  # the other indices' scores as with HOG's row in the product
            want = alone[r].scores(feats[r]).numpy()
            spread = float(want.max() - want.min())
            assert np.abs(none_hog[r].numpy() - want).max() <= 0.03 * spread

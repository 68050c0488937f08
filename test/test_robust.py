"""The beyond-the-paper mechanisms on hand-made cases, and the presets."""

import numpy as np
import pytest

from mpf_ros.core.config import PRESETS, EngineConfig, engine_config_from_preset
from mpf_ros.core.decide.confidence import discount_stationary, sequence_quality
from mpf_ros.core.sequence.engine import MPFEngine, run_batch
from mpf_ros.core.errors import ConfigError
from mpf_ros.core.sequence.fusion import distinctiveness_weights
from mpf_ros.core.sequence.hmm import local_contrast, normalise_robust


def test_paper_preset_is_exactly_the_defaults():
    assert engine_config_from_preset('paper') == EngineConfig()
    assert PRESETS['paper'] == {}


def test_robust_preset_values_and_overrides():
    cfg = engine_config_from_preset('robust')
    assert (cfg.o_thresh, cfg.v_max, cfg.fusion, cfg.template_standardise,
            cfg.quality_measure, cfg.step_penalty, cfg.stationary_discount, cfg.motion_model,
            cfg.accept_on, cfg.accept_confidence) == \
        (0.0, 5, 'mpf', True, 'sequence', 0.0, 0.5, 'speed', 'confidence', 0.99)
    old = engine_config_from_preset('robust-window')
    assert (old.motion_model, old.step_penalty, old.accept_on) == ('window', 0.5, 'quality')
    assert engine_config_from_preset('paper').stationary_discount == 0.0
    with pytest.raises(ValueError, match='stationary_discount'):
        EngineConfig(stationary_discount=1.5)
    assert engine_config_from_preset('robust', v_max=2).v_max == 2
    with pytest.raises(ValueError, match='preset'):
        engine_config_from_preset('best')


def test_local_contrast_removes_a_local_offset():
    d = np.r_[np.full(20, 10.0), np.full(20, 50.0)]
    d[5] = 8.0
    d[30] = 48.0  # the same dip, on a higher plateau
    e = local_contrast(d, 10)
    assert e[5] == pytest.approx(e[30])
    assert e[5] < -2 and abs(e[12]) < 1e-9


def test_robust_normalisation_ignores_outlying_templates():
    d = np.r_[np.linspace(1.0, 2.0, 99), 1000.0]  # one near-blank template far away
    minmax = (d.max() - d) / (d.max() - d.min())
    assert minmax[50] > 0.99  # min-max squashes every template next to the best
    o = normalise_robust(d, 0.001, 0.5, 0.5)
    assert o[0] == pytest.approx(0.999) and o[-1] == 0.001
    assert o[40] < 0.25 + 0.001 or o[40] == 0.001


def test_distinctiveness_weights_favour_a_sharp_peak():
    n = 100
    sharp = np.full(n, 0.2)
    sharp[40] = 0.999
    flat = np.full(n, 0.9)
    flat[70] = 0.91  # barely above the rest
    w = distinctiveness_weights(np.stack([sharp, flat]), ('sad', 'hog'), 10)
    assert w[0] > 3 * w[1] and w.sum() == pytest.approx(2.0)
    w_none = distinctiveness_weights(np.full((2, n), 0.5), ('sad', 'hog'), 10)
    assert np.all(w_none == 1.0)


def test_template_standardisation_silences_a_template_close_to_everything():
    n, frames = 50, 30
    rng = np.random.default_rng(0)
    d = rng.uniform(5, 10, (frames, n))
    for i in range(frames):
        d[i, i] = 2.0  # the true template
        d[i, 45] = 1.5 + 0.01 * rng.random()  # a generic template, closest to every frame
    paper = run_batch({'sad': d}, EngineConfig(methods='sad', fusion='none'))
    assert all(r.template == 45 for r in paper[5:])
    ts = run_batch({'sad': d}, EngineConfig(methods='sad', fusion='none', o_thresh=0.0,
                                            template_standardise=True, template_prior=5.0))
    assert sum(r.template == r.frame for r in ts[10:]) >= 18


def test_sequence_quality_is_margin_of_best_path():
    final = np.full(40, -20.0)
    final[10] = -5.0
    assert sequence_quality(final, 10, 5) == pytest.approx(np.exp(-15.0))
    final[30] = -5.0  # an equally good path elsewhere: no margin
    assert sequence_quality(final, 10, 5) == 1.0
    assert sequence_quality(final[:5], 2, 10) == 1.0


def test_robust_engine_streams_like_batch():
    rng = np.random.default_rng(1)
    d = {m: rng.random((30, 60)) for m in ('sad', 'hog', 'cnn', 'cnnd')}
    cfg = engine_config_from_preset('robust')
    eng = MPFEngine(60, cfg)
    stream = [eng.step({m: d[m][i] for m in d}) for i in range(30)]
    batch = run_batch(d, cfg)
    assert [(r.template, r.quality) for r in stream] == [(r.template, r.quality) for r in batch]
    assert sum(stream[-1].vote_weights.values()) == pytest.approx(3.0)  # MPF keeps 3 of 4
    weighted = engine_config_from_preset('robust', fusion='weighted')
    res = run_batch(d, weighted)
    assert sum(res[-1].vote_weights.values()) == pytest.approx(1.0)  # weighted: shares


def test_step_penalty_prefers_the_reference_speed_and_matches_brute_force():
    from mpf_ros.core.sequence.hmm import viterbi
    rng = np.random.default_rng(7)
    n, tau, v_max, eps = 30, 8, 2, 0.001
    e = np.log(rng.uniform(0.3, 0.6, (tau, n)))
    steady = 3 + np.arange(tau)          # 1 template per frame
    fast = 3 + 2 * np.arange(tau) - 2    # starts behind and catches up at 2 per frame
    e[np.arange(tau), steady] = np.log(0.9)
    e[np.arange(tau), np.clip(fast, 0, n - 1)] = np.maximum(
        e[np.arange(tau), np.clip(fast, 0, n - 1)], np.log(0.92))
    cost = -0.5 * np.abs(np.arange(v_max + 1) - 1.0)
    path, scores = viterbi(e, v_max, eps, step_cost=cost)
    np.testing.assert_array_equal(path, steady)
    # brute force over the dense transition with the same in-window costs
    t = np.full((n, n), np.log(eps))
    for j in range(n):
        for d in range(v_max + 1):
            if j + d < n:
                t[j, j + d] = cost[d]
    s = e[0].copy()
    for i in range(1, tau):
        s = (s[:, None] + t).max(axis=0) + e[i]
    np.testing.assert_allclose(scores[-1], s)


def test_stationary_discount_counts_distinct_templates():
    q = 1e-6
    assert discount_stationary(q, (7,) * 20, 0.5) == pytest.approx(q ** 0.1)  # k=1 of tau/2=10
    assert discount_stationary(q, tuple(range(20)), 0.5) == q  # moving: unchanged
    assert discount_stationary(q, tuple(i // 2 for i in range(20)), 0.5) == q  # half speed
    assert discount_stationary(q, tuple(i // 4 for i in range(20)), 0.5) == \
        pytest.approx(q ** 0.5)  # quarter speed: 5 distinct of 10
    assert discount_stationary(1.0, (7,) * 20, 0.5) == 1.0  # no margin stays no margin


def test_stationary_discount_lowers_confidence_only_while_standing_still():
    # The query moves along templates 0..29, then stands still at template 30 for 30 frames
    # (a station stop); template 50, a place further on, looks even more like the stop's view
    # than the true one does (Nordland's station stop at frames 3255-3305 fails like this).
    rng = np.random.default_rng(3)
    n, moving, stopped = 60, 30, 30
    true = np.r_[np.arange(moving), np.full(stopped, moving)]
    d = rng.uniform(5, 10, (moving + stopped, n))
    d[np.arange(len(true)), true] = 2.0
    d[moving:, 50] = 1.0
    base = engine_config_from_preset('robust-window', stationary_discount=0.0)
    base = base.replace(methods='sad', fusion='none')
    plain = run_batch({'sad': d}, base)[5:]
    disc = run_batch({'sad': d}, base.replace(stationary_discount=0.5))[5:]
    assert [r.template for r in disc] == [r.template for r in plain]  # the same matches
    assert all(r.template == true[r.frame] for r in disc[:moving - 5])
    for p, r in zip(plain, disc):
        f = min(1.0, len(set(r.path)) / (0.5 * len(r.path)))
        assert r.quality == pytest.approx(p.quality ** f)
        if f == 1.0:
            assert r.quality == p.quality  # a moving path is not touched
    # standing on the look-alike for the whole buffer is one observation repeated, and the
    # discounted confidence says so: next to "no margin at all", where it was a clear margin
    wrong = [i for i, r in enumerate(disc) if r.template == 50 and len(set(r.path)) == 1]
    assert len(wrong) >= 8
    assert all(plain[i].quality < 0.4 and disc[i].quality > 0.8 for i in wrong)


def test_reference_speed_moves_the_step_penalty_centre():
    from mpf_ros.core.sequence.hmm import step_costs, viterbi
    rng = np.random.default_rng(11)
    n, tau, v_max = 60, 10, 5
    e = np.log(rng.uniform(0.3, 0.5, (tau, n)))
    twice = 4 + 2 * np.arange(tau)        # the query moves 2 templates per frame
    once = 4 + np.arange(tau)             # a look-alike at 1 per frame, slightly weaker
    e[np.arange(tau), twice] = np.log(0.9)
    e[np.arange(tau), once] = np.maximum(e[np.arange(tau), once], np.log(0.8))
    one = engine_config_from_preset('robust-window')
    two = engine_config_from_preset('robust-window', reference_speed=2.0)
    path1, _ = viterbi(e, v_max, 0.001, step_cost=step_costs(one))
    path2, _ = viterbi(e, v_max, 0.001, step_cost=step_costs(two))
    np.testing.assert_array_equal(path1, once)    # centred on 1: the 2x path pays 0.5 a frame
    np.testing.assert_array_equal(path2, twice)   # centred on 2: it is the free one
    np.testing.assert_allclose(step_costs(two),
                               -0.5 * np.abs(np.arange(v_max + 1) - 2.0))
    with pytest.raises(ValueError, match='reference_speed'):
        engine_config_from_preset('robust-window', reference_speed=0.0)
    with pytest.raises(ValueError, match='reference_speed'):
        engine_config_from_preset('robust-window', reference_speed=6.0)


def _stop_between_templates(match_on, stop_change=0.01):
    """A robot at the mapping speed along templates 0 .. 12 that moves on half a template
    and stops there, between templates 12 and 13 (both match its view alike): the frames
    of its stop, ``(frame, template, speed, confidence, accepted)`` each."""
    n = 40
    cfg = engine_config_from_preset('robust', match_on=match_on)
    eng = MPFEngine(n, cfg, map_steps=np.ones(n))  # a textured map: one step per template
    out = []
    for t in range(30):
        em = np.full(n, -2.0)
        if t <= 12:
            em[t], change = 0.0, 1.0
        else:
            em[12] = em[13] = -0.3
            change = 0.5 if t == 13 else stop_change  # half a template, then the stop
        r = eng.push(em, np.ones(len(cfg.methods)), change, change)
        out.append((t, r.template, r.speed, r.confidence, r.accepted))
    return out


def test_a_stop_between_two_templates_reports_the_posterior_s_best_window():
    """Stopped between templates 12 and 13, the posterior splits between them (about .53 /
    .45) with a little mass on 14 (the path that drove on a template before it stopped).
    The best path's end is 12, so the confidence around it (11 .. 13) leaves 14's mass out:
    .98, not accepted for the whole stop. ``match_on='window-at-stop'`` reports
    13, whose window 12 .. 14 holds .99+: the same place, accepted. While moving both
    rules report the same."""
    path = _stop_between_templates('path')
    window = _stop_between_templates('window-at-stop')
    stop = [i for i, r in enumerate(path) if r[0] >= 16]
    assert all(path[i][1] == 12 and path[i][2] == 0.0 for i in stop)
    assert all(0.97 < path[i][3] < 0.99 and not path[i][4] for i in stop)
    assert all(window[i][1] == 13 and window[i][2] == 0.0 for i in stop)
    assert all(window[i][3] >= 0.99 and window[i][4] for i in stop)
    moving = [i for i, r in enumerate(path) if r[2] not in (0.0, None) and r[0] <= 14]
    assert len(moving) >= 8
    assert all(path[i] == window[i] for i in moving)
    # a view that changes by more than the slowest moving class would change it (1/3 map
    # step) may be a robot that drove on: the path's end is reported, as with 'path'
    assert engine_config_from_preset('robust').slowest_speed() == pytest.approx(1 / 3)
    assert _stop_between_templates('window-at-stop', 0.4) == _stop_between_templates('path', 0.4)


def test_window_mode_is_the_best_window_of_the_posterior():
    from mpf_ros.core.decide.confidence import posterior_confidence, window_mode
    final = np.log(np.array([0.01, 0.005, 0.5, 0.47, 0.017, 0.001]))
    assert int(np.argmax(final)) == 2
    assert window_mode(final, 1, 1.0) == 3     # 2 .. 4 holds .987, 1 .. 3 only .975
    assert posterior_confidence(final, 3, 1, 1.0) > posterior_confidence(final, 2, 1, 1.0)
    assert window_mode(final, 0, 1.0) == 2     # radius 0: the argmax
    assert window_mode(np.zeros(5), 1, 1.0) == 1  # ties: the smallest index
    rng = np.random.default_rng(5)
    for _ in range(20):
        f = rng.normal(0, 3, 30)
        best = window_mode(f, 2, 0.7, 0.8)
        conf = [posterior_confidence(f, k, 2, 0.7, 0.8) for k in range(30)]
        assert conf[best] == pytest.approx(max(conf))


def test_fast_path_window_mode_counts_the_templates_it_did_not_score():
    """The fast path's window over the active templates (sorted) and, for each template
    of the window outside them, the weight the sample's templates stand for."""
    from mpf_ros.core.decide.confidence import sparse_window_mode, window_mode
    rng = np.random.default_rng(8)
    cfg = engine_config_from_preset('robust')
    r, t = cfg.confidence_radius, cfg.confidence_temperature
    n = 50
    f = rng.normal(0, 2, n)
    everything = np.arange(n)
    pos = sparse_window_mode(f, everything, np.zeros(n, bool), 1.0, n, r, t)
    assert pos == window_mode(f, r, t)
    idx = np.sort(rng.choice(n, 20, replace=False))
    pure = np.zeros(20, bool)
    pure[::4] = True
    pos = sparse_window_mode(f[idx], idx, pure, 1.0, n, r, t)
    z = np.exp((f[idx] - f[idx].max()) / cfg.confidence_temperature)
    dense = np.full(n, z[pure].mean())
    dense[idx] = z
    mass = [dense[max(0, k - 1):k + 2].sum() for k in idx]
    assert pos == int(np.argmax(mass))


def test_match_on_values_are_checked():
    assert engine_config_from_preset('robust').match_on == 'path'
    assert engine_config_from_preset('paper').match_on == 'path'
    with pytest.raises(ConfigError, match='match_on: expected one of'):
        engine_config_from_preset('robust', match_on='middle')
    with pytest.raises(ConfigError, match="match_on: 'window' needs motion_model 'speed'"):
        engine_config_from_preset('paper', match_on='window')
    # nothing happens under the window model (it has no stationary path)
    cfg = engine_config_from_preset('robust', motion_model='window', match_on='window-at-stop')
    assert cfg.match_on == 'window-at-stop' and not cfg.match_by_window(0.0, 0.0)
    from experiments.sweep import preset_config  # sweep --match-on
    assert preset_config('robust', match_on='window-at-stop').match_on == 'window-at-stop'
    assert preset_config('paper', match_on='window').match_on == 'path'

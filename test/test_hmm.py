"""Equations of the engine: normalisation, transition window, Viterbi, quality, dynamic start."""

import numpy as np
import pytest

from mpf_ros.core.config import EngineConfig
from mpf_ros.core.sequence.engine import MPFEngine
from mpf_ros.core.sequence.hmm import (column_quality, normalise_observation, ratio_at, shifted_max,
                              viterbi, viterbi_step, viterbi_step_dense)


def test_normalisation_matches_equation_2():
    d = np.array([0.0, 1.0, 2.0, 4.0])
    o = normalise_observation(d, eps=0.001, o_thresh=0.5)
    # (max - d) / (max - min) - eps = [1, .75, .5, 0] - .001; below .5 floored to eps
    np.testing.assert_allclose(o, [0.999, 0.749, 0.001, 0.001])
    assert o.min() >= 0.001 and o.max() <= 0.999


def test_flat_distances_are_uninformative_not_nan():
    o = normalise_observation(np.full(5, 3.0))
    assert np.all(np.isfinite(o)) and np.all(o == 0.999)
    o = normalise_observation(np.array([1.0, np.nan, 2.0]))
    assert np.all(o == 0.999)


@pytest.mark.parametrize('n', [1, 2, 3, 6, 7, 40, 301])
def test_o_n_step_equals_dense_transition_with_ties(n):
    rng = np.random.default_rng(n)
    for _ in range(30):
        prev = np.round(rng.normal(size=n) * 3) / 2  # many exact ties
        fast = viterbi_step(prev, 5, np.log(1e-3))
        dense = viterbi_step_dense(prev, 5, np.log(1e-3))
        np.testing.assert_array_equal(fast[0], dense[0])
        np.testing.assert_array_equal(fast[1], dense[1])


def test_transition_window_is_zero_to_vmax_forward():
    prev = np.full(20, -100.0)
    prev[10] = 0.0
    best, arg = viterbi_step(prev, 5, np.log(1e-3))
    assert np.all(best[10:16] == 0.0) and np.all(arg[10:16] == 10)
    # outside the window the jump costs log(eps)
    assert best[9] == pytest.approx(np.log(1e-3)) and arg[9] == 10
    assert best[16] == pytest.approx(np.log(1e-3))


def test_viterbi_follows_a_diagonal_and_dense_gives_same_path():
    rng = np.random.default_rng(0)
    e = np.log(rng.uniform(0.001, 0.3, (12, 50)))
    truth = 7 + 2 * np.arange(12)
    e[np.arange(12), truth] = np.log(0.999)
    e[5, 40] = 0.0  # a single-frame distractor
    path, _ = viterbi(e, 5, 0.001)
    np.testing.assert_array_equal(path, truth)
    dense_path, _ = viterbi(e, 5, 0.001, dense=True)
    np.testing.assert_array_equal(path, dense_path)


def test_quality_ratio_of_logs():
    e = np.log(np.array([0.5, 0.5, 0.999, 0.5, 0.9]))
    # window R=1 around index 2 excludes 1..3; the best outside is 0.9
    assert column_quality(e, 1) == pytest.approx(np.log(0.999) / np.log(0.9))
    assert ratio_at(e, 2, 10) == 1.0  # nothing outside the window


def test_dynamic_start_drop_and_abs_rules():
    eng = MPFEngine(10, EngineConfig(methods='sad', fusion='none'))
    q = np.array([0.9, 0.9, 0.9, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2])
    assert eng.sequence_start(q) == 3  # quality improves by .7 at column 3
    q_flat = np.full(10, 0.5)
    assert eng.sequence_start(q_flat) == 0
    rising = np.array([0.2, 0.2, 0.2, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9])
    assert eng.sequence_start(rising) == 0  # paper: only a drop starts a sequence
    eng_abs = MPFEngine(10, EngineConfig(methods='sad', fusion='none', dynamic_rule='abs'))
    # code rule: |min dQ| >= q_t; min dQ here is 0 -> no start
    assert eng_abs.sequence_start(rising) == 0
    assert eng_abs.sequence_start(q) == 3
    # the start must leave at least s_min frames
    late = np.array([0.9] * 8 + [0.1, 0.1])
    assert eng.sequence_start(late) == 0


def test_no_match_before_s_min_frames():
    cfg = EngineConfig(methods='sad', fusion='none', s_min=5)
    eng = MPFEngine(30, cfg)
    for i in range(4):
        d = np.abs(np.arange(30) - i).astype(float)
        r = eng.step({'sad': d})
        assert not r.localized and r.template == -1 and np.isnan(r.quality)
    r = eng.step({'sad': np.abs(np.arange(30) - 4).astype(float)})
    assert r.localized and r.template == 4 and r.sequence_length == 5


def test_engine_rejects_wrong_sized_distances():
    eng = MPFEngine(30, EngineConfig(methods='sad', fusion='none'))
    with pytest.raises(ValueError, match='expected 30 distances'):
        eng.step({'sad': np.zeros(29)})


@pytest.mark.parametrize('n', [1, 2, 5, 9, 60])
def test_viterbi_fast_backtrack_equals_dense_with_ties(n):
    rng = np.random.default_rng(100 + n)
    for tau in (1, 2, 7, 20):
        e = np.round(rng.normal(size=(tau, n)) * 2) / 2  # many ties
        p1, s1 = viterbi(e, 5, 0.001)
        p2, s2 = viterbi(e, 5, 0.001, dense=True)
        np.testing.assert_array_equal(p1, p2)
        np.testing.assert_array_equal(s1, s2)


def test_shifted_max_is_its_definition_on_every_map_length():
    """A speed state's entry (``hmm.shifted_max``, the velocity filter's inner step) equals
    ``max(src[k - step], max(src[k - d] for d in jitter) + cost)`` element by element, also on
    maps shorter than the step and with sources at -inf; the scratch row's content does not
    matter."""
    rng = np.random.default_rng(3)
    for n in range(1, 9):
        for step in range(6):
            for jitter in ((), (step - 1,), (step + 1,), (step - 1, step + 1)):
                jitter = tuple(d for d in jitter if 0 <= d <= 5)
                src = rng.normal(size=n)
                src[rng.random(n) < 0.25] = -np.inf
                want = np.full(n, -np.inf)
                for k in range(n):
                    cands = [src[k - step]] if k - step >= 0 else []
                    cands += [src[k - d] - 1.0 for d in jitter if 0 <= k - d < n]
                    if cands:
                        want[k] = max(cands)
                row, tmp = np.full(n, 7.0), np.full(n, 5.0)
                shifted_max(row, src, step, jitter, -1.0, tmp)
                np.testing.assert_array_equal(row, want, err_msg=f'{n} {step} {jitter}')

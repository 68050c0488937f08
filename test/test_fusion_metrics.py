"""Fusion rules, vote weights and the precision-recall metrics on hand-made cases."""

import numpy as np
import pytest

from mpf_ros.core.config import EngineConfig
from mpf_ros.core.sequence.engine import MPFEngine, run_batch
from mpf_ros.core.sequence.fusion import RULES, drop_furthest_from_mean, vote_within_window
from mpf_ros.core.eval.metrics import GroundTruth, pr_curve, summarise

METHODS = ('sad', 'hog', 'cnn', 'cnnd')


def _obs(best_indices, n=100, low=0.1):
    o = np.full((len(best_indices), n), low)
    for i, b in enumerate(best_indices):
        o[i, b] = 0.999
    return o


def test_paper_rule_drops_method_furthest_from_mean():
    keep = drop_furthest_from_mean(_obs([10, 12, 11, 80]), METHODS, 10)
    assert keep.tolist() == [True, True, True, False]


def test_paper_rule_needs_three_methods():
    assert drop_furthest_from_mean(_obs([10, 80]), ('sad', 'hog'), 10).all()


@pytest.mark.parametrize('fusion', sorted(RULES))
@pytest.mark.parametrize('m', [2, 3, 4])
def test_rules_over_a_subset_of_the_map_are_the_rules_over_the_map(fusion, m):
    """The fast path's sparse columns (``index``: each column's template) give what the rule
    gives over the whole map when the templates left out score lowest: best indices and +-R
    in templates, not in columns (the weighted rule with two methods too)."""
    rng = np.random.default_rng(m)
    for trial in range(40):
        full = np.full((m, 300), 1e-6)
        cols = np.sort(rng.choice(300, 40, replace=False))
        sub = rng.uniform(0.05, 0.95, (m, 40))
        if trial % 2:  # methods that agree to within a few templates
            for i in range(m):
                sub[i, min(39, 20 + int(rng.integers(0, 3)))] = 0.99
        full[:, cols] = sub
        want = RULES[fusion](full, METHODS[:m], 10)
        got = RULES[fusion](sub, METHODS[:m], 10, index=cols)
        assert got.dtype == want.dtype
        np.testing.assert_allclose(got, want, rtol=1e-12)


def test_code_rule_keeps_all_when_all_agree_or_none_agree():
    assert vote_within_window(_obs([10, 12, 11, 13]), METHODS, 10).all()
    assert vote_within_window(_obs([10, 40, 70, 95]), METHODS, 10).all()


def test_code_rule_drops_lowest_observation_at_winner():
    o = _obs([10, 12, 50, 90])  # sad & hog agree (score 1), cnn, cnnd alone
    o[0, 12] = 0.9  # at the winner's (hog's) best index sad is good,
    o[2, 12] = 0.6  # cnn fair and cnnd worst (0.1): cnnd is dropped
    keep = vote_within_window(o, METHODS, 10)
    # tie between sad and hog broken in order cnn, cnnd, hog, sad -> hog wins
    assert keep.tolist() == [True, True, True, False]


def test_vote_weights_are_fraction_of_frames_kept():
    n = 60
    cfg = EngineConfig(fusion='mpf', s_min=5, s_max=20)
    d = {}
    for m, off in zip(METHODS, (0, 0, 0, 30)):
        d[m] = np.stack([np.abs(np.arange(n) - ((i + off) % n)).astype(float)
                         for i in range(25)])
    results = run_batch(d, cfg)
    last = results[-1]
    assert last.template == 24
    assert last.vote_weights['cnnd'] == 0.0
    assert last.vote_weights['sad'] == 1.0


def test_streaming_equals_batch():
    rng = np.random.default_rng(3)
    n, frames = 80, 40
    d = {m: rng.random((frames, n)) for m in METHODS}
    for i in range(frames):
        for m in METHODS:
            d[m][i, (i * 2) % n] -= 0.5
    for fusion in ('none', 'mpf', 'mpf-code'):
        cfg = EngineConfig(fusion=fusion)
        batch = run_batch(d, cfg)
        eng = MPFEngine(n, cfg)
        stream = [eng.step({m: d[m][i] for m in METHODS}) for i in range(frames)]
        assert [(r.template, r.quality, r.sequence_length) for r in batch] == \
            [(r.template, r.quality, r.sequence_length) for r in stream]


def test_metrics_on_a_hand_made_case():
    gt = GroundTruth([frozenset({0}), frozenset({1}), frozenset({2}), frozenset({3})])
    templates = [0, 1, 9, 3]
    quality = [0.1, 0.2, 0.3, 0.4]
    s = summarise(templates, quality, gt)
    assert s['recall_at_1'] == 0.75
    assert s['recall_at_100p'] == 0.5  # first two accepted correct, third wrong
    # PR points: (p, r) = (1, .25), (1, .5), (.667, .5), (.75, .75)
    assert s['max_f1'] == pytest.approx(0.75)
    assert s['auc'] == pytest.approx(0.25 + 0.25 + 0 + 0.25 * 0.75)


def test_code_recall_convention_counts_only_rejections_as_misses():
    quality = np.array([0.1, 0.2, 0.3, 0.9])
    correct = np.array([True, False, True, True])
    has = np.ones(4, bool)
    std = pr_curve(quality, correct, has, 'standard')
    code = pr_curve(quality, correct, has, 'code')
    # at threshold .3: TP=2; standard recall 2/4; code: rejected with a match = 1 -> 2/3
    i = list(std['thresholds']).index(0.3)
    assert std['recall'][i] == 0.5 and code['recall'][i] == pytest.approx(2 / 3)


def test_ground_truth_forms(tmp_path):
    p = tmp_path / 'gt.csv'
    p.write_text('query_index,reference_indices\n0,0 1\n1,1 2 3\n')
    gt = GroundTruth.from_csv(p)
    assert gt.correct(1, 3) and not gt.correct(0, 2)
    tol = GroundTruth.from_tolerance(5, 5, 1)
    assert tol.sets[0] == {0, 1} and tol.sets[4] == {3, 4}
    pos = GroundTruth.from_positions(np.array([[0, 0], [10, 0], [20, 0]]),
                                     np.array([[9, 0]]), 5.0)
    assert pos.sets[0] == {1}

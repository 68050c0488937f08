"""The decision of one frame (core/decide/decision.py) and the posterior it reads
(core/decide/posterior.py): what is published, how sure it is and the interval around it."""

import math

import numpy as np
import pytest

from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.core.decide.decision import decide
from mpf_ros.core.decide.posterior import INTERVAL_LEVEL, Belief
from mpf_ros.core.decide.verify import PEAK_RADIUS, SHIFT, Verdict
from mpf_ros.core.eval.metrics import (GroundTruth, interval_coverage, precision_text,
                                       true_place)
from mpf_ros.core.sequence.engine import MatchResult

CFG = engine_config_from_preset('robust')


def _result(template=50, accepted=False, confidence=0.5):
    return MatchResult(frame=30, status='localized', template=template, quality=0.5,
                       accepted=accepted, sequence_length=20,
                       path=tuple(range(template - 4, template + 1)), confidence=confidence)


def test_belief_mass_and_interval_by_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(40):
        w = rng.random(60) ** 6
        b = Belief(w)
        c = int(rng.integers(0, 60))
        for r in (0, 1, 3, 10):
            lo, hi = max(0, c - r), min(59, c + r)
            assert b.mass(c, r) == pytest.approx(w[lo:hi + 1].sum() / w.sum())
        lo, hi = b.interval(c, 0.9)
        assert w[lo:hi + 1].sum() >= 0.9 * w.sum() * (1 - 1e-9)
        r = max(c - lo, hi - c)  # the narrowest: one template less holds less
        if r > 0:
            assert w[max(0, c - r + 1):min(59, c + r - 1) + 1].sum() < 0.9 * w.sum()
        part = b.within(c - 5, c + 5)
        lo, hi = max(0, c - 5), min(59, c + 5)
        assert part.mass(c, 2) == pytest.approx(
            w[max(lo, c - 2):min(hi, c + 2) + 1].sum() / w[lo:hi + 1].sum())
    assert Belief(np.zeros(5)).interval(2) == (0, 4) and Belief(np.zeros(5)).mass(2, 1) == 0
    with pytest.raises(ValueError, match='weights'):
        Belief(np.ones((2, 2)))


def test_a_peaked_belief_gives_a_narrow_interval_and_a_flat_one_the_whole_map():
    w = np.full(100, 1e-9)
    w[40] = 1.0
    assert Belief(w).interval(40, INTERVAL_LEVEL) == (40, 40)
    assert Belief(np.ones(100)).interval(50, INTERVAL_LEVEL) == (3, 97)  # 95 of 100


def test_an_engine_acceptance_stands_where_it_is_and_verification_marks_it():
    w = np.exp(-0.5 * (np.arange(100) - 50.0) ** 2)
    r = decide(_result(accepted=True, confidence=0.999), Belief(w), Verdict(3, True, 90, 10),
               CFG, 100)
    assert (r.template, r.accepted, r.verified) == (50, True, True)
    assert r.confidence == 0.999 and r.interval_low <= 50 <= r.interval_high


def test_a_verified_match_near_the_engines_is_accepted_at_its_shift_with_its_confidence():
    w = np.exp(-0.5 * ((np.arange(100) - 51.0) / 1.5) ** 2)
    r = decide(_result(), Belief(w), Verdict(1, True, 90, 10), CFG, 100)
    assert (r.template, r.accepted, r.verified) == (51, True, True)
    assert r.path[-1] == 51
    # the confidence is that of the published template, on the stretch the verifier compared
    part = w[50 - SHIFT:50 + SHIFT + 1]
    near = w[51 - CFG.confidence_radius:51 + CFG.confidence_radius + 1]
    assert r.confidence == pytest.approx(near.sum() / part.sum())
    assert r.verify_ratio == pytest.approx(9.0)


def test_a_verified_shift_beyond_the_tolerance_is_reported_there_but_not_accepted():
    """Neighbouring templates share most of their view: geometry that peaks further than the
    ground truth's tolerance from the engine's match disagrees on the position along the
    route, and the decision does not act on the disagreement."""
    w = np.ones(100)
    for s in (PEAK_RADIUS + 1, -SHIFT):
        r = decide(_result(), Belief(w), Verdict(s, True, 90, 10), CFG, 100)
        assert r.template == 50 + s and not r.accepted and not r.verified
    r = decide(_result(), Belief(w), Verdict(-PEAK_RADIUS, True, 90, 10), CFG, 100)
    assert r.accepted and r.template == 50 - PEAK_RADIUS


def test_an_unverified_or_unlocalized_frame_is_left_as_the_engine_said():
    res = _result(confidence=0.7)
    r = decide(res, None, Verdict(0, False, 5, 10), CFG, 100)
    assert (r.template, r.accepted, r.confidence) == (50, False, 0.7)
    assert r.interval_low == -1 and r.verify_ratio == pytest.approx(0.5)
    lost = MatchResult(frame=0, status='not_localized')
    assert decide(lost, Belief(np.ones(10)), Verdict(0, True, 9, 1), CFG, 10) is lost
    r = decide(res, Belief(np.ones(100)), Verdict(0, False, 5, math.inf), CFG, 100)
    assert math.isnan(r.verify_ratio)


def test_precision_of_nothing_accepted_is_null_with_its_count():
    assert precision_text(None, 0) == 'null (0 accepted)'
    assert precision_text(0.98765, 12) == '0.988'


def test_interval_coverage_counts_intervals_that_hold_the_true_place():
    gt = GroundTruth([frozenset({3, 4, 5}), frozenset(), frozenset({8, 9, 10}),
                      frozenset({0, 1})])
    assert true_place(gt, 0) == 4 and true_place(gt, 1) is None and true_place(gt, 3) == 1
    c = interval_coverage([(4, 4), (0, 9), (5, 8), None], gt, 0.95)
    assert c['n_intervals'] == 2 and c['interval_coverage'] == 0.5
    assert c['interval_level'] == 0.95 and c['interval_median_width'] == 2.5
    assert interval_coverage([None], gt, 0.9)['interval_coverage'] is None


def test_a_tempered_belief_is_the_posterior_at_a_higher_temperature_and_widens_the_interval():
    logw = -0.5 * (np.arange(50) - 20.0) ** 2
    b = Belief(np.exp(logw))
    t = b.tempered(2.0)
    np.testing.assert_allclose(t.w, np.exp(logw / 2.0))
    assert b.tempered(1.0) is b
    lo1, hi1 = b.interval(20, 0.95)
    lo2, hi2 = t.interval(20, 0.95)
    assert lo2 <= lo1 and hi2 >= hi1 and (hi2 - lo2) > (hi1 - lo1)
    # restricted alike
    assert b.within(18, 22).tempered(2.0).interval(20, 0.999) == (18, 22)


def test_a_belief_from_log_weights_is_the_belief_from_their_exp():
    rng = np.random.default_rng(3)
    logw = rng.normal(size=80) * 4
    logw[5] = -np.inf
    a, b = Belief(np.exp(logw - logw.max())), Belief.from_log(logw)
    for c in (0, 5, 40, 79):
        assert a.interval(c, 0.95) == b.interval(c, 0.95)
        assert a.mass(c, 2) == pytest.approx(b.mass(c, 2))
        assert a.tempered(2.0).interval(c) == b.tempered(2.0).interval(c)


def test_a_frame_that_matches_its_place_worse_than_off_the_route_is_not_accepted():
    """With an off-route level, the newest frame itself must match the published template at
    least that well: an engine acceptance, or a verified one at its shift, is withdrawn
    where the frame's own emission there is below the level (the robot has just left the
    route, and the sequence's memory still holds it on it)."""
    w = np.exp(-0.5 * (np.arange(100) - 50.0) ** 2)
    level = CFG.off_route_level
    assert level is not None
    good, bad = (lambda k: level + 0.5), (lambda k: level - 0.5)
    kept = decide(_result(accepted=True, confidence=0.999), Belief(w), None, CFG, 100,
                  frame_evidence=good)
    cut = decide(_result(accepted=True, confidence=0.999), Belief(w), None, CFG, 100,
                 frame_evidence=bad)
    assert kept.accepted and not cut.accepted and cut.template == kept.template
    moved = decide(_result(), Belief(w), Verdict(1, True, 90, 10), CFG, 100,
                   frame_evidence=lambda k: level + 0.5 if k == 51 else level - 0.5)
    assert moved.template == 51 and moved.accepted
    assert not decide(_result(), Belief(w), Verdict(1, True, 90, 10), CFG, 100,
                      frame_evidence=bad).accepted
    import dataclasses
    paper_like = dataclasses.replace(CFG, off_route_level=None)  # no level: no such check
    assert decide(_result(accepted=True, confidence=0.999), Belief(w), None, paper_like, 100,
                  frame_evidence=bad).accepted

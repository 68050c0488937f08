"""The velocity-state model, the calibrated confidence, the speed and stop protocol."""

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mpf_ros.core.config import EngineConfig, engine_config_from_preset
from mpf_ros.core.sequence.engine import MPFEngine
from mpf_ros.core.errors import ConfigError, MPFError
from mpf_ros.core.decide.confidence import posterior_confidence
from mpf_ros.core.sequence.hmm import SpeedFilter
from mpf_ros.core.eval.metrics import GroundTruth
from mpf_ros.core.eval.speeds import (PROFILES, breakdown, featureless_frames, frames_since_change,
                                 profile, query_stride, reference_stride_ground_truth,
                                 schedule_ground_truth)

ROOT = Path(__file__).resolve().parents[1]
METHODS = ('sad', 'hog', 'cnn', 'cnnd')



def on_map(preset: str, **overrides):
    """A preset's configuration without the off-route state (``core/sequence/offroute.py``):
    for synthetic routes whose stretches of noise stand for something else than a place the
    map lacks (a hub, a far-away start, a kidnap)."""
    import dataclasses
    return dataclasses.replace(engine_config_from_preset(preset, **overrides),
                               off_route_level=None)

def route_distances(positions, n_templates, seed=0, noise=0.3, width=2.0):
    """Synthetic distances of a robot at ``positions`` (template units, one per frame): every
    method sees a dip of ``width`` templates around the true place plus independent noise."""
    rng = np.random.default_rng(seed)
    k = np.arange(n_templates)
    out = []
    for p in positions:
        base = 1.0 - np.exp(-0.5 * ((k - p) / width) ** 2)
        out.append({m: base + noise * rng.random(n_templates) for m in METHODS})
    return out


def run(cfg, frames, n):
    eng = MPFEngine(n, cfg)
    return [eng.step(d) for d in frames]


@pytest.mark.parametrize('speed', [0.0, 1 / 3, 0.5, 2 / 3, 1.0, 4 / 3, 2.0, 3.0])
def test_robust_preset_tracks_every_speed_without_being_told(speed):
    n = 400
    start = 20.0
    pos = start + speed * np.arange(60)
    res = run(engine_config_from_preset('robust'), route_distances(pos, n, seed=1), n)
    late = res[30:]
    # within one template (the confidence radius) of the template nearest to the robot
    err = [abs(r.template - np.floor(p + 0.5)) for r, p in zip(late, pos[30:])]
    assert max(err) <= 1, (speed, err)
    assert all(r.speed == pytest.approx(speed) for r in late[-10:])


def test_speed_changes_within_one_traverse_are_followed():
    n = 500
    steps = [1.0] * 30 + [3.0] * 30 + [0.0] * 20 + [0.5] * 30 + [2.0] * 30
    pos = 10 + np.concatenate(([0.0], np.cumsum(steps[:-1])))
    frames = route_distances(pos, n, seed=2, noise=1.5)
    res = run(engine_config_from_preset('robust'), frames, n)
    # after a change the filter needs a few frames of evidence; then it is on the place
    settled = [i for i in range(len(steps)) if i >= 8 and len(set(steps[i - 8:i + 1])) == 1]
    err = np.array([abs(res[i].template - pos[i]) for i in settled])
    assert np.mean(err <= 1) >= 0.9 and err.max() <= 3
    # the robust-window preset, whose step penalty assumes the mapping speed, loses the 3x stretch
    old = run(engine_config_from_preset('robust-window'), frames, n)
    paper = run(EngineConfig(), frames, n)
    fast = range(40, 60)
    assert sum(abs(res[i].template - pos[i]) <= 1 for i in fast) == len(fast)
    assert sum(abs(old[i].template - pos[i]) <= 1 for i in fast) < len(fast) / 2
    right = [sum(abs(r.template - p) <= 1 for r, p in zip(x, pos)) for x in (res, paper, old)]
    assert right[0] > right[1] > right[2]


def test_a_kidnapped_robot_is_relocalised():
    n = 400
    pos = np.r_[50 + np.arange(40), 300 + np.arange(40)]  # teleported at frame 40
    res = run(engine_config_from_preset('robust'), route_distances(pos, n, seed=3), n)
    assert abs(res[39].template - pos[39]) <= 1
    assert res[40].template < 200 or res[40].confidence < 0.99  # not trusted while it jumps
    assert all(abs(r.template - p) <= 1 for r, p in zip(res[50:], pos[50:]))
    # trusted again once the new place has a sequence of its own (the synthetic dip is two
    # templates wide, so the mass within +-1 hovers around the threshold)
    assert np.mean([r.accepted for r in res[70:]]) >= 0.5


def test_a_match_that_jumps_is_published_but_not_accepted():
    """accept_continuity: the frame at which the estimate jumps (here the kidnapped robot's
    new place) is not accepted, whatever its confidence; matches and confidences are the same
    either way, and a match that continues the previous one at the path's speed is accepted."""
    from mpf_ros.core.decide.confidence import continues
    assert continues(10, 11, 1.0) and continues(10, 12, 1.0) and continues(10, 10, 0.5)
    assert continues(10, 13, 3.0) and continues(10, 12, 3.0) and continues(10, 10, 0.0)
    assert not continues(10, 13, 1.0) and not continues(10, 9, 1.0)
    assert not continues(None, 10, 1.0) and not continues(10, 10, float('nan'))
    n = 400
    pos = np.r_[50 + np.arange(40), 300 + np.arange(40)]  # teleported at frame 40
    frames = route_distances(pos, n, seed=3)
    # any confidence passes, so what holds a frame back is the continuity alone
    # (without the off-route state: the kidnap's far frames are what this is about)
    on = run(on_map('robust', accept_confidence=0.0), frames, n)
    off = run(on_map('robust', accept_confidence=0.0, accept_continuity=False), frames, n)
    assert [(r.template, r.confidence) for r in on] == [(r.template, r.confidence) for r in off]
    jumps = [i for i, r in enumerate(on) if r.localized and not r.continues]
    assert jumps and any(40 <= i <= 45 for i in jumps)  # the estimate reaching the new place
    assert all(not on[i].accepted and (off[i].accepted or off[i].frame < 10) for i in jumps)
    assert all(a.accepted == (b.accepted and a.continues) for a, b in zip(on, off))
    assert on[4].localized and not on[4].continues  # the first match continues nothing
    assert engine_config_from_preset('robust').accept_continuity
    assert not engine_config_from_preset('paper').accept_continuity
    with pytest.raises(ConfigError, match='accept_continuity: expected true or false'):
        engine_config_from_preset('robust', accept_continuity='yes')


def test_confidence_is_a_probability_and_low_for_a_look_alike():
    n = 300
    pos = 40 + np.arange(50)
    frames = route_distances(pos, n, seed=4)
    res = run(engine_config_from_preset('robust'), frames, n)
    conf = np.array([r.confidence for r in res if r.localized])
    assert np.all((conf >= 0.0) & (conf <= 1.0))
    assert res[-1].confidence > 0.99 and res[-1].accepted
    # the same route twice in the map (a look-alike 150 templates on): never sure of either
    twin = [{m: np.minimum(d[m], np.roll(d[m], 150)) for m in d} for d in frames]
    res2 = run(engine_config_from_preset('robust'), twin, n)
    assert all(r.confidence < 0.6 and not r.accepted for r in res2 if r.localized)
    assert all(np.isnan(r.confidence) for r in res2 if not r.localized)


def test_posterior_confidence_by_hand():
    final = np.array([0.0, -10.0, -10.0, -np.log(3.0), -10.0])  # match 0; a rival at 3
    c = posterior_confidence(final, 0, 1, 1.0)
    expect = (1 + np.exp(-10)) / (1 + 3 * np.exp(-10) + 1 / 3)
    assert c == pytest.approx(expect)
    assert posterior_confidence(final, 0, 4, 1.0) == pytest.approx(1.0)
    # a lower temperature trusts the margin more; less evidence trusts it less
    assert posterior_confidence(final, 0, 1, 0.5) > c > posterior_confidence(final, 0, 1, 1.0,
                                                                              0.5)


def test_filter_backtrack_is_a_path_of_the_model():
    f = SpeedFilter(50, (0.0, 0.5, 1.0, 1.5, 2.0, 3.0), 5, 2.0, 1.0, 0.95, 0.001, 20)
    rng = np.random.default_rng(5)
    for _ in range(30):
        f.step(np.log(rng.uniform(0.01, 1.0, 50)))
    final = f.final()
    path, speeds = f.backtrack(int(np.argmax(final)), 20)
    assert path.shape == (20,) and path[-1] == int(np.argmax(final))
    steps = np.diff(path)
    jumps = (steps < 0) | (steps > 4)
    assert np.all((steps >= 0) | jumps)
    assert set(np.round(speeds, 3)) <= {0.0, 0.5, 1.0, 1.5, 2.0, 3.0}
    # the half-speed class alternates its two steps
    half = [st for st, v in zip(f.states, f.state_speed) if v == 0.5]
    assert sorted(step for _, step, _ in half) == [0, 1]


def test_paper_preset_keeps_quality_acceptance_and_adds_a_confidence():
    n = 200
    pos = 30 + np.arange(40)
    res = run(EngineConfig(), route_distances(pos, n, seed=6), n)
    for r in res:
        if r.localized:
            assert r.accepted == (r.quality <= 0.1)
            assert 0.0 <= r.confidence <= 1.0
    assert EngineConfig().accept_on == 'quality' and EngineConfig().motion_model == 'window'


@pytest.mark.parametrize('bad', [
    {'accept_confidence': 1.5}, {'accept_confidence': -0.1},
    {'accept_confidence': float('nan')}, {'confidence_temperature': 0.0},
    {'speed_classes': (1.0, 0.5)}, {'speed_change_cost': -1.0},
    {'motion_model': 'warp'}, {'accept_on': 'vibes'},
    {'motion_model': 'speed', 'step_penalty': 0.5},
    {'stop_view_cost': -1.0}, {'stop_view_cost': float('nan')},
    {'move_view_cost': -1.0}, {'move_view_cost': float('nan')}, {'view_evidence': 'on'},
    {'speed_free_classes': (1.0, 0.5)}, {'speed_free_classes': (-1.0,)},
    {'speed_free_classes': ('fast',)},
])
def test_bad_engine_values_are_refused_with_the_reason(bad):
    name = next(iter(bad))
    with pytest.raises(ConfigError, match=name):
        EngineConfig(**bad)


@pytest.mark.parametrize('speed', [4.0, 5.0])
def test_a_robot_faster_than_3x_is_followed(speed):
    """The classes go to v_max (4x and 5x entered from their neighbours): a 4x or 5x robot is
    followed, also one that accelerates to it from 1x; classes that stop at 3x lose it
    (README: Faster than 3x)."""
    n = 600
    pos = 20.0 + speed * np.arange(60)
    frames = route_distances(pos, n, seed=1)
    default = run(engine_config_from_preset('robust'), frames, n)
    to3 = run(engine_config_from_preset(
        'robust', speed_classes=(0.0, 0.5, 1.0, 1.5, 2.0, 3.0)), frames, n)
    late = range(30, 60)
    assert all(abs(default[i].template - pos[i]) <= 1 for i in late)
    assert all(default[i].speed == pytest.approx(speed) for i in late[-10:])
    assert not all(to3[i].speed == pytest.approx(speed) for i in late[-10:])
    steps = [1.0] * 30 + [speed] * 40
    pos = 10 + np.concatenate(([0.0], np.cumsum(steps[:-1])))
    res = run(engine_config_from_preset('robust'), route_distances(pos, n, seed=3), n)
    assert all(abs(res[i].template - pos[i]) <= 1 for i in range(45, 70))


def test_the_fast_classes_are_entered_only_from_their_neighbours():
    """Up to 3x any class changes to any other at once; 4x only from 3x and 5x, 5x only from
    4x: a path cannot leap from 1x to 5 templates ahead in one frame."""
    f = SpeedFilter(50, (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0), 5, 2.0, 1.0, 0.95, 0.001, 20,
                    3.0)
    sp = f.state_speed
    for s2 in range(f.n_states):
        came = {sp[s1] for s1 in range(f.n_states) if f.source_states[s2, s1]}
        want = {3.0: {0, .5, 1, 1.5, 2, 3, 4}, 4.0: {3, 4, 5},
                5.0: {4, 5}}.get(sp[s2], {0, .5, 1, 1.5, 2, 3})
        assert came == want, (sp[s2], came)
    # a 1x path one frame on: nothing reaches 5 templates ahead but the jump
    prev = np.full((f.n_states, 50), -50.0)
    prev[[i for i in range(f.n_states) if sp[i] == 1.0], 10] = 0.0
    f.reset()
    f.step(prev.max(axis=0))
    f.scores[0][:] = prev
    cur = f.step(np.zeros(50))
    assert cur[:, 15].max() < cur[:, 13].max() - 1.0


def test_a_robot_between_2x_and_3x_is_followed_with_a_class_of_its_own():
    """5/2 is not a default class (README: Classes at 2/3 and 4/3); given, it is entered
    from 2x and 3x only, and a robot at 2.5x is followed at its own speed."""
    n = 400
    pos = 20.0 + 2.5 * np.arange(60)
    frames = route_distances(pos, n, seed=1)
    classes = (0.0, 1 / 3, 0.5, 2 / 3, 1.0, 4 / 3, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0)
    res = run(engine_config_from_preset('robust', speed_classes=classes), frames, n)
    late = range(30, 60)
    assert all(abs(res[i].template - np.floor(pos[i] + 0.5)) <= 1 for i in late)
    assert all(res[i].speed == pytest.approx(2.5) for i in late[-10:])
    default = run(engine_config_from_preset('robust'), frames, n)
    assert not any(default[i].speed == pytest.approx(2.5) for i in late)


def test_a_robot_between_3x_and_4x_is_followed_by_the_default_classes():
    """7/2 is a default class (README: Classes at 2/3 and 4/3), entered from 3x and 4x only
    (4x now from 7/2 and 5x): a 3.5x robot is followed on its place at its own speed and
    accepted; the classes before (3x, then 4x) follow it a jitter step off every other frame
    and are never sure of it."""
    n = 400
    pos = 20.0 + 3.5 * np.arange(60)
    frames = route_distances(pos, n, seed=1)
    late = range(30, 60)
    res = run(engine_config_from_preset('robust'), frames, n)
    assert all(res[i].template == np.floor(pos[i] + 0.5) for i in late)
    assert all(res[i].speed == pytest.approx(3.5) for i in late)
    assert all(res[i].accepted for i in late)
    before = run(engine_config_from_preset(
        'robust', speed_classes=(0.0, 1 / 3, 0.5, 2 / 3, 1.0, 4 / 3, 1.5, 2.0, 3.0, 4.0, 5.0)),
        frames, n)
    assert max(abs(before[i].template - np.floor(pos[i] + 0.5)) for i in late) >= 2
    assert not any(before[i].accepted for i in late)
    f = SpeedFilter(50, EngineConfig().speed_classes, 5, 2.0, 1.0, 0.95, 0.001, 20, 3.0, 0.5,
                    EngineConfig().speed_free_classes)
    sp = f.state_speed
    came = {v: {sp[s1] for s1 in range(f.n_states) if f.source_states[s2, s1]}
            for s2, v in enumerate(sp)}
    assert came[3.5] == {3.0, 3.5, 4.0} and came[4.0] == {3.5, 4.0, 5.0}
    assert came[5.0] == {4.0, 5.0} and 3.5 in came[3.0] and 3.5 not in came[1.0]


def test_the_classes_between_are_entered_only_from_the_classes_beside_them():
    """2/3 only from 1/2 and 1, 4/3 only from 1 and 3/2, 5/2 only from 2 and 3 (and the
    crawl 1/3 from standing still and half speed): a speed between two coarser classes is
    reached through one of them, so a path that lags or leads the robot cannot take one up
    from anywhere at once; with no free set every class up to ``free_max`` is entered from
    every other."""
    classes = (0.0, 1 / 3, 0.5, 2 / 3, 1.0, 4 / 3, 1.5, 2.0, 2.5, 3.0)
    for free_speeds, expect in (((0.0, 0.5, 1.0, 1.5, 2.0, 3.0),
                                 {1 / 3: {0, 1 / 3, .5}, 2 / 3: {.5, 2 / 3, 1},
                                  4 / 3: {1, 4 / 3, 1.5}, 2.5: {2, 2.5, 3}}),
                                (None, {1 / 3: {0, 1 / 3, .5}})):
        f = SpeedFilter(50, classes, 5, 2.0, 1.0, 0.95, 0.001, 20, 3.0, 0.5, free_speeds)
        sp = f.state_speed
        free = {v for v in classes if v not in expect}
        for s2 in range(f.n_states):
            came = {sp[s1] for s1 in range(f.n_states) if f.source_states[s2, s1]}
            v = sp[s2]
            # a free class: every free class and the restricted classes beside it
            want = expect.get(v, free | {classes[i] for i in (classes.index(v) - 1,
                                                               classes.index(v) + 1)
                                         if 0 <= i < len(classes) and classes[i] in expect})
            assert {round(x, 6) for x in came} == {round(x, 6) for x in want}, (v, came)
        # a restricted class has paid a change at the start of a traverse
        assert all((c > 0) == (v in expect) for c, v in zip(f.start_cost, sp))


def test_profiles_are_deterministic_and_mix_speeds():
    for name in PROFILES:
        a, b = profile(name, 500), profile(name, 500)
        assert np.array_equal(a.source, b.source) and np.array_equal(a.repeat, b.repeat)
        steps = np.diff(a.source)
        if name.startswith('speed-'):  # one constant speed: its mean step is that speed
            v = float(name.split('-', 1)[1])
            assert abs(steps.mean() - v) < 0.02, name
            assert set(steps.tolist()) <= {int(v), int(v) + 1}, name
        else:
            assert set(steps.tolist()) >= {0, 1, 2}, name
        assert np.all(np.diff(a.source) >= 0) and a.source[-1] < 500
        assert np.array_equal(a.repeat[1:], a.source[1:] == a.source[:-1])
    mixed = profile('mixed', 2000)
    assert {0, 1, 2, 3} <= set(np.diff(mixed.source).tolist())
    with pytest.raises(ConfigError, match='speed profile'):
        profile('teleport', 100)


def test_ground_truth_follows_the_protocol():
    gt = GroundTruth.from_tolerance(100, 100, 1)
    s = query_stride(100, 3)
    g = schedule_ground_truth(gt, s)
    assert len(g) == 34 and g.sets[5] == frozenset({14, 15, 16})
    r = reference_stride_ground_truth(gt, 2, 100)
    assert r.sets[10] == frozenset({4, 5, 6})  # query 10 is right at reference 9..11
    assert all(r.sets[i] for i in range(100))
    # template t stands for reference frame 2t: correct when a correct frame is within 1
    assert all(abs(2 * t - i) <= 2 for i in range(100) for t in r.sets[i])
    p = profile('stop-and-go', 100)
    gp = schedule_ground_truth(gt, p)
    assert all(gp.sets[i] == gt.sets[int(p.source[i])] for i in range(len(p)))
    with pytest.raises(ConfigError, match='stride'):
        query_stride(100, 0)
    with pytest.raises(ConfigError, match='stride'):
        reference_stride_ground_truth(gt, -2, 100)


@pytest.mark.parametrize('flags, message', [
    (['--query-stride', '-2'], '--query-stride: expected an integer >= 1'),
    (['--reference-stride', '0'], '--reference-stride: expected an integer >= 1'),
    (['--speed-profile', 'mixed', '--query-stride', '2'], 'without --query-stride'),
    (['--preset', 'robust', '--accept-confidence', '2'], 'accept_confidence'),
    (['--preset', 'robust', '--stop-view-cost', '-3'], 'stop_view_cost'),
    (['--preset', 'robust', '--move-view-cost', '-3'], 'move_view_cost'),
    (['--query-viewpoint-shift', '0.7'], '--query-viewpoint-shift: expected a fraction'),
    (['--stop-noise', '-1'], '--stop-noise: expected grey levels in [0, 100]'),
    (['--stop-noise', 'nan'], '--stop-noise: expected grey levels in [0, 100]'),
    (['--preset', 'robust', '--accept-min-evidence', '-3'], 'accept_min_evidence'),
    (['--preset', 'robust', '--hindsight-frames', '20'], 'hindsight_frames'),
    (['--preset', 'robust', '--speed-free-min', '-1'], 'speed_free_min: expected 0'),
    (['--preset', 'robust', '--speed-free-classes', '2,1'], 'speed_free_classes: expected'),
    (['--preset', 'robust', '--speed-free-classes', 'most'], '--speed-free-classes: expected'),
    (['--preset', 'robust', '--speed-classes', '0,1/0'], '--speed-classes: expected'),
])
def test_evaluate_refuses_bad_protocol_values(tmp_path, flags, message):
    proc = subprocess.run(
        [sys.executable, '-m', 'mpf_ros', 'evaluate', '--reference', str(tmp_path),
         '--query', str(tmp_path), '--tolerance', '1', *flags],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0
    assert message in proc.stderr, proc.stderr


def test_unknown_profile_is_refused_by_the_cli(tmp_path):
    proc = subprocess.run(
        [sys.executable, '-m', 'mpf_ros', 'evaluate', '--reference', str(tmp_path),
         '--query', str(tmp_path), '--tolerance', '1', '--speed-profile', 'zigzag'],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0 and 'zigzag' in proc.stderr


def test_protocol_on_stored_descriptors(demo_stores, demo_route):
    from mpf_ros.tools import speed_protocol
    ref, query = demo_stores
    gt = GroundTruth(demo_route.ground_truth)
    ns = argparse.Namespace(query_stride=1, reference_stride=2, speed_profile='mixed')
    r2, q2, g2 = speed_protocol.apply(ref, query, gt, ns, None)
    sched = profile('mixed', query.n_templates)
    assert r2.n_templates == (ref.n_templates + 1) // 2
    assert q2.n_templates == len(sched) == len(g2)
    i = len(sched) // 2
    assert np.array_equal(q2.descriptors['sad'][i],
                          query.descriptors['sad'][int(sched.source[i])])
    with pytest.raises(MPFError, match='without --query-stride'):
        speed_protocol.apply(ref, query, gt, argparse.Namespace(
            query_stride=2, reference_stride=1, speed_profile='mixed'), None)


def _restricted(v, free_max, free_min, free_speeds=None):
    """Is a class of speed v entered only from its neighbours? Faster than free_max, moving
    slower than free_min, or (free_speeds given) not one of free_speeds: the thirds, 5/2."""
    return v > free_max + 1e-9 or 0 < v < free_min - 1e-9 or (
        free_speeds is not None and not any(abs(v - u) < 1e-9 for u in free_speeds))


def _allowed_change(speeds, free_max, free_min, c1, c2, free_speeds=None):
    """May class c2 be entered from class c1 by a change (the model's rule, written out)?
    Free classes (standing still, and free_min .. free_max, among free_speeds) from each
    other; the others (crawls below free_min, the fast classes above free_max, the classes
    between) only from a neighbour, and a free class from a restricted neighbour too."""
    free = [c for c, v in enumerate(speeds) if not _restricted(v, free_max, free_min,
                                                                 free_speeds)]
    if c1 in free and c2 in free:
        return True
    return abs(c1 - c2) <= 1


# free_max inf: every class from every class; 1.0: the 2x and 3x classes only from their
# neighbours (the default's 4x and 5x, scaled down to a small map); free_min 0.5: the 1/3
# class only from standing still and half speed (and they from it)
@pytest.mark.parametrize('speeds, free_max, free_min, free_speeds', [
    ((0.0, 0.5, 1.0, 2.0), float('inf'), 0.0, None),
    ((0.0, 0.5, 1.0, 2.0, 3.0), 1.0, 0.0, None),
    ((0.0, 1 / 3, 0.5, 1.0, 2.0), 1.0, 0.5, None),
    # restricted at both ends and three multi-phase classes (1/3, 1/2, 3/2): the shared
    # maximum over the free classes and the per-class maxima over phases
    ((0.0, 1 / 3, 0.5, 1.0, 1.5, 2.0, 3.0), 2.0, 0.5, None),
    # the thirds and 5/2 between the coarser classes, entered only from their neighbours
    ((0.0, 1 / 3, 0.5, 2 / 3, 1.0, 4 / 3, 1.5, 2.0, 2.5, 3.0), 3.0, 0.5,
     (0.0, 0.5, 1.0, 1.5, 2.0, 3.0))])
@pytest.mark.parametrize('with_stay', [False, True])
def test_speed_filter_equals_the_dense_recursion(speeds, free_max, free_min, free_speeds,
                                                 with_stay):
    """The filter's O(N x states) step against the explicit (state, template) x (state,
    template) transition matrix: the same scores, and the backtracked path scores what the
    best final state scores (also with a stay cost on the stationary state's own carry that
    changes from frame to frame, ``stay_view_cost``)."""
    rng = np.random.default_rng(8)
    stays = rng.uniform(0.0, 3.0, 12) if with_stay else np.zeros(12)
    n, mu, jit, mem = 14, 2.0, 1.0, 0.95
    f = SpeedFilter(n, speeds, 3, mu, jit, mem, 0.001, 20, free_max, free_min, free_speeds)
    s_n = f.n_states
    t = np.full((s_n, n, s_n, n), f.log_eps)
    for s2, entries in enumerate(f.entries):
        prev_phase = f.states[s2][2]
        for d, cost in entries:
            for j in range(n - d):
                for s1 in range(s_n):
                    if s1 == prev_phase:
                        v = cost
                    elif _allowed_change(speeds, free_max, free_min, f.states[s1][0],
                                         f.states[s2][0], free_speeds):
                        v = cost - mu
                    else:
                        continue
                    t[s1, j, s2, j + d] = max(t[s1, j, s2, j + d], v)
    emissions = np.log(rng.uniform(0.05, 1.0, (12, n)))
    (stop,) = np.flatnonzero(f.stationary)

    def trans(i):  # the transitions into frame i: the stationary state's own carry (its
        # steps 0 and 1) pays the stay cost, or a change of class to itself at mu, whichever
        # is cheaper; never below the jump
        ti = t.copy()
        for j in range(n):
            for d in (0, 1):
                if j + d < n:
                    ti[stop, j, stop, j + d] = max(t[stop, j, stop, j + d] - min(stays[i], mu),
                                                   f.log_eps)
        return ti
    # the first frame: a restricted class (faster than free_max, moving slower than
    # free_min, or a third) has paid the change that enters it
    start = np.array([mu if _restricted(v, free_max, free_min, free_speeds) else 0.0
                      for v in f.state_speed])
    dense = emissions[0][None, :] - start[:, None]
    history = [dense]
    for i, e in enumerate(emissions):
        got = f.step(e, stay_cost=float(stays[i]))
        if f.t == 0:
            np.testing.assert_allclose(got, dense)
            continue
        dense = mem * (history[-1][:, :, None, None] + trans(i)).max(axis=(0, 1)) + e[None, :]
        history.append(dense)
        np.testing.assert_allclose(got, dense, rtol=1e-12, atol=1e-12)
    # the backtracked path, scored under the same recursion, reaches the best final score
    final = f.final()
    path, speeds = f.backtrack(int(np.argmax(final)), len(emissions))
    states = f.last_states
    score = emissions[0][path[0]]
    for i in range(1, len(path)):
        score = mem * (score + trans(i)[states[i - 1], path[i - 1], states[i], path[i]]) + \
            emissions[i][path[i]]
    assert score == pytest.approx(final.max(), rel=1e-12)
    assert np.array_equal(speeds, [f.state_speed[s] for s in states])


def test_calibration_picks_the_smallest_temperature_that_keeps_every_run_precise(capsys):
    """``sweep --calibrate``: one wrong match per run with a score margin of 2 over five
    rivals is accepted below T ~ 0.32 (confidence 1 / (1 + 5 exp(-2 / T)) >= 0.99), which
    drops that run's precision of accepted to 50 / 51; the rule takes the next grid value."""
    from experiments.sweep import calibrate, precision_rule
    n = 10
    sure = np.full(n, -10.0)
    sure[0] = 0.0
    doubt = np.full(n, -50.0)
    doubt[0], doubt[5:] = 0.0, -2.0
    finals = [(i, 0, 1.0, sure) for i in range(50)] + [(50, 0, 1.0, doubt)]
    correct = np.array([True] * 50 + [False])
    cont = np.ones(51, bool)
    collected = {(name, 'forward', 'stride 1'): (finals, correct, 51, cont)
                 for name in ('a', 'b')}
    args = argparse.Namespace(temperatures='0.2,0.25,0.3,0.35,0.4')
    out = calibrate(collected, args)
    for fold in ('a', 'b', '(all)'):
        assert out['folds'][fold]['temperature'] == 0.35
        assert out['folds'][fold]['train_min_precision'][0.3] < 0.99
    held = out['folds']['a']['held_out']['forward / stride 1']
    assert held['wrong'] == 0 and held['n_accepted'] == 50
    assert '0.35' in capsys.readouterr().out
    # the robust preset accepts only a match that continues the previous one: a wrong match
    # that jumped is never accepted, so the smallest temperature keeps every run precise
    jumped = {k: (f, c, p, np.r_[np.ones(50, bool), False])
              for k, (f, c, p, _) in collected.items()}
    assert calibrate(jumped, args)['folds']['(all)']['temperature'] == 0.2
    # no temperature of the grid is enough: the most cautious one
    assert precision_rule({'r': {0.2: (0.0, 0.5), 0.3: (0.0, 0.9)}}, [0.2, 0.3], 0.99) == 0.3


def test_viewpoint_shift_moves_the_view_sideways_and_keeps_the_size():
    from mpf_ros.core.describe.imageops import viewpoint_shift
    h, w = 60, 200
    img = np.repeat(np.tile(np.arange(w, dtype=np.uint8), (h, 1))[:, :, None], 3, axis=2)
    assert viewpoint_shift(img, 0.0) is img
    right, left = viewpoint_shift(img, 0.25), viewpoint_shift(img, -0.25)
    assert right.shape == left.shape == img.shape and right.dtype == np.uint8
    row_r, row_l = right[h // 2, :, 0].astype(int), left[h // 2, :, 0].astype(int)
    # turned right: the content moves left by a quarter, no zoom (one grey level a column)
    assert row_r[0] == 50 and row_r[149] == 199 and np.all(np.diff(row_r[:150]) == 1)
    assert row_r[150] == 198  # the strip that comes into view mirrors the edge
    assert row_l[50] == 0 and row_l[199] == 149 and row_l[0] == 50
    assert np.array_equal(right[0], right[-1])  # rows untouched
    for bad in (0.5, -0.5, 0.9):
        with pytest.raises(ValueError, match='viewpoint shift'):
            viewpoint_shift(img, bad)


def test_query_viewpoint_shift_reaches_the_descriptors_and_the_cache(tmp_path, demo_route):
    import cv2
    import json

    from mpf_ros.tools import speed_protocol
    from mpf_ros.tools.traverse import extractor_config, load_or_build
    folder = tmp_path / 'query'
    folder.mkdir()
    for i, f in enumerate(demo_route.query[:30]):
        cv2.imwrite(str(folder / f'{i:04d}.png'), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    ecfg = extractor_config(('sad',))
    cache = tmp_path / 'cache'
    plain = load_or_build(folder, ecfg, None, cache)
    ns = argparse.Namespace(query_viewpoint_shift=0.2)
    transform, variant = speed_protocol.query_transform(ns)
    shifted = load_or_build(folder, ecfg, None, cache, transform=transform, variant=variant)
    assert shifted.n_templates == plain.n_templates == 30
    assert not np.array_equal(shifted.descriptors['sad'], plain.descriptors['sad'])
    assert len(list(cache.glob('*.npz'))) == 2  # one cache entry each, neither overwritten
    again = load_or_build(folder, ecfg, None, cache, transform=transform, variant=variant)
    assert np.array_equal(again.descriptors['sad'], shifted.descriptors['sad'])
    assert speed_protocol.query_transform(argparse.Namespace(query_viewpoint_shift=None)) == \
        (None, '')
    with pytest.raises(ValueError, match='variant'):
        load_or_build(folder, ecfg, None, cache, transform=transform)
    stored = tmp_path / 'q.npz'
    plain.save(stored)
    with pytest.raises(MPFError, match='needs the images'):
        load_or_build(stored, ecfg, None, None, transform=transform, variant=variant)
    # frames a profile repeats are extracted again from the shifted images (with noise)
    from mpf_ros.core.describe.extractor import FeatureExtractor
    gt = GroundTruth.from_tolerance(30, 30, 1)
    ns = argparse.Namespace(query_stride=1, reference_stride=1, speed_profile='ramp',
                            query_viewpoint_shift=0.2)
    _, q2, _ = speed_protocol.apply(plain, shifted, gt, ns, folder,
                                    extractor=FeatureExtractor(ecfg))
    sched = profile('ramp', 30)
    t = int(np.flatnonzero(sched.repeat)[0])
    src = int(sched.source[t])
    d = q2.descriptors['sad'][t].astype(int)
    assert np.abs(d - shifted.descriptors['sad'][src]).mean() < \
        0.5 * np.abs(d - plain.descriptors['sad'][src]).mean()
    assert not np.array_equal(d, shifted.descriptors['sad'][src])  # 3 grey levels of noise
    # --stop-noise 0: a repeat is the frame itself again
    ns.stop_noise = 0.0
    _, q0, _ = speed_protocol.apply(plain, shifted, gt, ns, folder,
                                    extractor=FeatureExtractor(ecfg))
    assert np.array_equal(q0.descriptors['sad'][t], shifted.descriptors['sad'][src])
    # ablation (and table) load the query the same way, shifted
    from experiments.table import load_dataset
    gt_csv = tmp_path / 'gt.csv'
    gt_csv.write_text('query_index,reference_indices\n' +
                      ''.join(f'{i},{i}\n' for i in range(30)))
    args = argparse.Namespace(reference=str(folder), query=str(folder), gt=gt_csv,
                              cache=str(cache), query_viewpoint_shift=0.2)
    ref_a, query_a, _ = load_dataset(args)
    assert not np.array_equal(query_a.descriptors['sad'], ref_a.descriptors['sad'])
    assert np.array_equal(query_a.descriptors['sad'], shifted.descriptors['sad'])
    # the CLI records it in the JSON (a map of the unshifted frames, the query shifted)
    out = tmp_path / 'e.json'
    subprocess.run([sys.executable, '-m', 'mpf_ros', 'evaluate', '--reference', str(folder),
                    '--query', str(folder), '--tolerance', '1', '--methods', 'sad',
                    '--query-viewpoint-shift', '-0.2', '--json', str(out)],
                   check=True, cwd=ROOT, capture_output=True, timeout=600)
    summary = json.loads(out.read_text())
    assert summary['query_viewpoint_shift'] == -0.2 and summary['n_queries'] == 30


def test_robust_accepts_only_after_half_a_memory_of_evidence(demo_stores):
    """Over its first few frames the posterior can single out a place that matched them all
    by chance (seen under a synthetic viewpoint shift on the Corridor): the robust preset
    accepts from 10 frames of evidence on; 0 gives the earlier matches back."""
    from mpf_ros.core.localizer import Localizer
    ref, query = demo_stores

    def run(**over):
        loc = Localizer(ref, engine_config_from_preset('robust', **over), load_extractor=False)
        out = []
        for i in range(40):
            r = loc.process_descriptors({m: query.descriptors[m][i] for m in loc.config.methods})
            out.append((r, loc.engine.evidence_seen))
        return out

    gated, free = run(), run(accept_min_evidence=0.0)
    assert engine_config_from_preset('robust').accept_min_evidence == 10.0
    assert engine_config_from_preset('paper').accept_min_evidence == 0.0
    # what the node's configure log and the demo print
    assert engine_config_from_preset('robust').acceptance_rule() == \
        'confidence >= 0.99 from 10 frames of evidence on, continuing the previous match ' \
        '(the confidence discounted by the share of matches revised 10 frames later); or ' \
        'geometrically verified (twice the decoys on the route) within 2 templates of the ' \
        "engine's match"
    assert engine_config_from_preset('paper').acceptance_rule() == 'quality <= 0.1'
    assert all(seen >= 10.0 for r, seen in gated if r.accepted)
    early = [i for i, (r, seen) in enumerate(free) if r.accepted and seen < 10.0]
    assert early and min(early) < 9  # the gate is what held them back
    # the same matches and confidences: only the acceptance differs
    assert [(r.template, r.confidence) for r, _ in gated] == \
        [(r.template, r.confidence) for r, _ in free]
    assert [r.accepted for r, _ in gated][20:] == [r.accepted for r, _ in free][20:]
    for bad in (-1.0, float('nan')):
        with pytest.raises(ConfigError, match='accept_min_evidence'):
            engine_config_from_preset('robust', accept_min_evidence=bad)


def test_viewpoint_table_summarises_the_runs(tmp_path):
    import json

    from experiments.viewpoint_table import summarise
    run = {'reference': 'r', 'query': 'q', 'n_queries': 111, 'recall_at_1': 0.3, 'auc': 0.2,
           'recall_at_100p': 0.0, 'precision_at_threshold': 0.0, 'recall_at_threshold': 0.0,
           'n_accepted': 1, 'n_accepted_wrong': 1, 'query_stride': 1,
           'speed_profile': 'mixed', 'query_viewpoint_shift': 0.15, 'preset': 'robust'}
    (tmp_path / 'corridor_rev_0.15_mixed.json').write_text(json.dumps(run))
    rows, table = summarise(tmp_path)
    assert len(rows) == 1 and rows[0]['direction'] == 'reverse' and rows[0]['shift'] == 0.15
    assert 'breakdown' not in rows[0]  # a run from before evaluate had one
    assert '| Corridor query -> ref | +0.15 | - | - | 0.30 / 0.000 (1, 1) |' in table
    # a run at one of the script's other speeds (SPEEDS=...) adds its column, and only it
    group = '8+ frames since a speed change, textured place'
    (tmp_path / 'corridor_rev_0.15_r2.json').write_text(json.dumps(
        {**run, 'speed_profile': None, 'recall_at_1': 0.5, 'breakdown': [
            {'group': group, 'n_frames': 9, 'n_with_match': 8, 'n_correct': 4,
             'n_accepted': 1, 'n_accepted_wrong': 1}]}))
    rows, table = summarise(tmp_path)
    assert len(rows) == 2 and rows[1]['speed'] == 'reference stride 2'
    from experiments.sweep import pooled_breakdown
    assert pooled_breakdown(rows) == [{
        'preset': 'robust', 'dataset': 'corridor', 'runs': 'constant speed', 'group': group,
        'n_frames': 9, 'n_with_match': 8, 'n_correct': 4, 'recall_at_1': 0.5,
        'n_accepted': 1, 'n_accepted_wrong': 1}]
    assert '| stride 1 | query stride 2 | profile mixed | reference stride 2 |' in table
    assert '|---|---|---|---|---|---|' in table and 'ramp' not in table
    assert '| Corridor query -> ref | +0.15 | - | - | 0.30 / 0.000 (1, 1) | 0.50 / 0.000 (1, 1) |' \
        in table
    # another shift (SHIFTS=...) adds its rows after the smaller one's; a dataset without
    # runs (DATASETS=...) has none
    (tmp_path / 'corridor_rev_-0.3_mixed.json').write_text(json.dumps(
        {**run, 'query_viewpoint_shift': -0.3}))
    rows, table = summarise(tmp_path)
    assert [r['shift'] for r in rows] == [0.15, 0.15, -0.3]
    assert table.index('| +0.15 |') < table.index('| -0.3 | - | - | 0.30 / 0.000 (1, 1) | - |')
    assert 'Gardens Point' not in table and 'Nordland' not in table


def test_hindsight_counts_the_reports_a_later_path_moved():
    """confidence.Hindsight: the report of frame t is checked against the path ``lag`` frames
    later; moved by more than the radius it counts as revised; the rate is the revised share
    of the checked reports (exponentially averaged), 0 before the first check."""
    from mpf_ros.core.decide.confidence import Hindsight
    h = Hindsight(lag=2, radius=1, horizon=1e6)
    assert h.update(0, 10, (10,)) == 0.0
    assert h.update(1, 11, (10, 11)) == 0.0
    assert h.update(2, 12, (10, 11, 12)) == 0.0          # frame 0: 10 -> 10, kept
    assert h.update(3, 13, (10, 12, 13, 14)) == 0.0      # frame 1: 11 -> 12, within +-1
    assert h.update(4, 40, (20, 30, 40)) == pytest.approx(1 / 3, rel=1e-4)  # 12 -> 20: moved
    # frame 5 is not localized: frame 3's report is not checked, and frame 5 has none
    assert h.update(5, None, ()) == pytest.approx(1 / 3, rel=1e-4)
    assert h.update(6, 42, (40, 41, 42)) == pytest.approx(1 / 4, rel=1e-4)  # frame 4: kept
    assert h.update(7, 43, (41, 42, 43)) == pytest.approx(1 / 4, rel=1e-4)  # frame 5: none
    assert h.update(8, 44, (50, 43, 44)) == pytest.approx(2 / 5, rel=1e-4)  # 42 -> 50: moved
    h.reset()
    assert h.rate == 0.0 and h.update(0, 5, (5,)) == 0.0
    # a path too short to reach back lag frames checks nothing
    h2 = Hindsight(lag=3, radius=0, horizon=1e6)
    for f in range(6):
        h2.update(f, f, (f,))
    assert h2.rate == 0.0
    # the average forgets: after many kept reports one old revision weighs little
    h3 = Hindsight(lag=1, radius=0, horizon=10)
    h3.update(0, 0, (0,))
    h3.update(1, 5, (3, 5))  # frame 0: 0 -> 3
    assert h3.rate == 1.0
    for f in range(2, 60):
        h3.update(f, f, (f - 1, f))
    assert 0.0 < h3.rate < 0.01


def test_hindsight_sets_the_start_aside_once_the_route_outnumbers_it():
    """The start's reports (not eligible: before the evidence gate) are revised as a matter
    of course; the rate is over the eligible ones alone only once as many of them have been
    checked: a single unrevised check after a start that kept moving is no record."""
    from mpf_ros.core.decide.confidence import Hindsight
    h = Hindsight(lag=1, radius=0, horizon=1e6)
    h.update(0, 100, (100,), eligible=False)
    for f in range(1, 4):  # the start: each report moved by the next path (3 of 3)
        h.update(f, 100 + 10 * f, (f, 100 + 10 * f), eligible=False)
    assert h.rate == 1.0
    h.update(4, 4, (3, 4), eligible=True)  # checks frame 3's report (start): moved
    assert h.rate == 1.0
    rates = [h.update(f, f, (f - 1, f), eligible=True) for f in range(5, 10)]
    # frame 4 is the first eligible report checked (at 5): 4 of 5 checks revised, then 4 of
    # 6, 4 of 7; from the 4th eligible check (as many as the start's 4) their own rate, 0
    assert rates[:3] == pytest.approx([4 / 5, 4 / 6, 4 / 7], rel=1e-4)
    assert rates[3:] == [0.0, 0.0]


def test_a_matcher_that_revises_itself_is_trusted_less():
    """The robust preset's hindsight discount: on a clean route nothing is revised and the
    confidence is what it is without the discount; where the engine keeps moving its own
    past matches (a noisy route that looks alike along its length), the share it revised
    lowers the confidence, and fewer matches are accepted."""
    n = 400
    pos = 30 + np.arange(80)
    clean = route_distances(pos, n, seed=6)
    on = run(engine_config_from_preset('robust'), clean, n)
    off = run(engine_config_from_preset('robust', hindsight_frames=0), clean, n)
    loc = [i for i, r in enumerate(on) if r.localized]
    assert all(on[i].revision_rate == 0.0 for i in loc)
    assert all(np.isnan(r.revision_rate) for r in off)
    assert [r.confidence for r in on] == pytest.approx([r.confidence for r in off], nan_ok=True)
    assert sum(r.accepted for r in on) > 40
    # a dip as wide as the noise is strong: the best path keeps rewriting where it was
    noisy = route_distances(pos, n, seed=7, noise=3.0, width=4.0)
    on = run(engine_config_from_preset('robust'), noisy, n)
    off = run(engine_config_from_preset('robust', hindsight_frames=0), noisy, n)
    assert [r.template for r in on] == [r.template for r in off]  # the matches are the same
    rate = np.array([r.revision_rate for r in on if r.localized])
    assert rate[-1] > 0.05
    c_on = np.array([r.confidence for r in on if r.localized])
    c_off = np.array([r.confidence for r in off if r.localized])
    later = rate > 0
    assert np.mean(c_on[later]) < np.mean(c_off[later])
    assert sum(r.accepted for r in on) <= sum(r.accepted for r in off)
    assert engine_config_from_preset('robust').hindsight_frames == 10
    assert engine_config_from_preset('paper').hindsight_frames == 0


def test_hindsight_checks_only_the_reports_that_could_be_accepted():
    """The start of a traverse (the first frames before ``accept_min_evidence``, here a robot
    whose first 6 frames show far-away places) is matched wrongly and then revised, as it
    should be: those reports could never be accepted, so once as many reports that could be
    have been checked (from 10 frames past the gate) as the start's, the rate is over those
    alone, 0 on the clean route. Until then the start's record counts, and it holds the first
    frames past the gate back: one or two unrevised checks are no record. Counted for good
    (every report eligible, as with no evidence gate) the start's revisions would discount
    the route long after."""
    n = 400
    rng = np.random.default_rng(3)
    pos = np.concatenate([rng.uniform(200, 380, 6), 30 + np.arange(70)])
    frames = route_distances(pos, n, seed=5)
    gated = run(on_map('robust'), frames, n)
    every = run(on_map('robust', accept_min_evidence=0.0), frames, n)
    loc = [i for i, r in enumerate(gated) if r.localized]
    assert gated[loc[0]].template > 150  # the start is matched to the far-away places
    first_check = 10 + engine_config_from_preset('robust').hindsight_frames  # gate + lag
    n_start = sum(1 for i in loc if i < 9)  # reported before the gate's 10 frames
    settled = next(i for i in loc if i >= first_check and gated[i].revision_rate == 0.0)
    assert 0 < settled - first_check < n_start  # the start counts until outnumbered
    assert all(gated[i].revision_rate == 0.0 for i in loc if i >= settled)
    assert min(gated[i].revision_rate for i in loc if first_check <= i < settled) > 0.3
    early = [i for i in loc if 10 <= i < settled]
    assert max(gated[i].revision_rate for i in early) > 0.5  # the start's record, meanwhile
    assert not any(gated[i].accepted for i in early if gated[i].revision_rate > 0.3)
    assert min(every[i].revision_rate for i in loc if first_check <= i < 30) > 0.1
    late = [i for i in loc if i >= 30]
    assert all(gated[i].accepted for i in late)
    assert sum(every[i].accepted for i in late) < len(late)


@pytest.mark.parametrize('bad, message', [
    ({'hindsight_frames': -1}, 'hindsight_frames: expected a whole number'),
    ({'hindsight_frames': 20}, 'at most|s_max - 1'),
    ({'hindsight_frames': 2.5}, 'hindsight_frames: expected a whole number'),
    ({'hindsight_horizon': 0.5}, 'hindsight_horizon: expected 1'),
])
def test_bad_hindsight_values_are_refused(bad, message):
    with pytest.raises(ConfigError, match=message):
        engine_config_from_preset('robust', **bad)


def test_a_path_that_stood_still_over_two_frames_pays_for_a_changing_view():
    """stay_view_cost (robust): a stretch where every method sees one generic place (a hub)
    a little closer than the rest; the robot drives on at 1x, its view changing by 0.8 map
    steps a frame (under the one-frame charge's ramp) and 1.6 over two frames. Without the
    two-frame charge the filter parks on the hub; with it, a path that stands there pays,
    and no frame is matched as standing on the hub. A robot that really stands (the view
    changing by 0.2 a frame and over two) is still followed as stopped."""
    rng = np.random.default_rng(11)
    n, k = 300, np.arange(300)
    pos = 20 + np.arange(80)
    frames = []
    for t, p in enumerate(pos):
        if 30 <= t < 60:
            d = {m: 1.0 + 0.3 * rng.random(n) for m in METHODS}
            for m in METHODS:
                d[m][100] = 1.1
        else:
            base = 1.0 - np.exp(-0.5 * ((k - p) / 2.0) ** 2)
            d = {m: base + 0.3 * rng.random(n) for m in METHODS}
        frames.append(d)

    def parked(stay, vc2=1.6):
        eng = MPFEngine(n, on_map('robust', stay_view_cost=stay))
        res = [eng.step(d, 0.8 if i else None, vc2 if i > 1 else None)
               for i, d in enumerate(frames)]
        return sum(r.template == 100 and r.speed == 0.0 for r in res[30:60])
    assert parked(0.0) >= 5
    assert parked(2.0) == 0
    assert parked(2.0, vc2=None) == parked(0.0)  # no two-frame change known: no charge
    assert engine_config_from_preset('robust').stay_view_cost == 2.0
    assert engine_config_from_preset('paper').stay_view_cost == 0.0
    # a stopped robot: the view changes by noise only, over one frame and over two
    stop = route_distances(np.full(40, 50.0), n, seed=12)
    eng = MPFEngine(n, engine_config_from_preset('robust'))
    res = [eng.step(d, 0.2 if i else None, 0.2 if i > 1 else None) for i, d in enumerate(stop)]
    assert all(abs(r.template - 50) <= 1 and r.speed == 0.0 for r in res[20:])
    with pytest.raises(ConfigError, match='stay_view_cost'):
        engine_config_from_preset('robust', stay_view_cost=-1.0)


def test_a_stopped_robot_keeps_the_confidence_it_had_when_it_stopped():
    """stationary_by_evidence (robust): while the path stands still its frames count by the
    evidence they held (a stopped camera's noise, 0.1 map steps a frame), so the confidence
    stays near what it was once the stop was found instead of falling with the share of
    distinct templates (1 template over 20 frames); while the path moves, every frame counts
    and both give the same confidence."""
    n = 200
    pos = np.concatenate([np.arange(20.0, 60.0), np.full(40, 60.0), np.arange(61.0, 91.0)])
    frames = route_distances(pos, n, seed=21, noise=0.6)
    change = np.where(np.diff(pos, prepend=pos[0] - 1) > 0, 1.0, 0.1)

    def run_once(by_evidence):
        eng = MPFEngine(n, engine_config_from_preset('robust',
                                                     stationary_by_evidence=by_evidence))
        res = [eng.step(d, float(change[i]) if i else None) for i, d in enumerate(frames)]
        # the path coasts on for a few frames (no map steps known here), then stands
        assert all(abs(r.template - pos[i]) <= 1 for i, r in enumerate(res[52:], 52))
        assert all(r.speed == 0.0 for r in res[52:80])
        return res
    held, diluted = run_once(True), run_once(False)
    assert min(r.confidence for r in held[60:80]) > 0.8
    assert max(r.confidence for r in diluted[60:80]) < 0.3
    moving = [i for i, r in enumerate(held) if r.localized and r.speed != 0.0]
    assert len(moving) > 60
    assert all(held[i].confidence == diluted[i].confidence for i in moving)
    assert engine_config_from_preset('robust').stationary_by_evidence is True
    assert engine_config_from_preset('paper').stationary_by_evidence is False
    with pytest.raises(ConfigError, match='stationary_by_evidence'):
        engine_config_from_preset('robust', stationary_by_evidence='yes')


def test_breakdown_shows_what_a_speed_change_and_a_featureless_place_cost():
    # 12 frames: 1x for 6, then 2x; wrong on the first two frames at 2x and at frame 10,
    # which lies in a featureless stretch of the map (templates 14-17)
    speed = np.array([1.0] * 6 + [2.0] * 6)
    assert frames_since_change(speed).tolist() == [0, 1, 2, 3, 4, 5, 0, 1, 2, 3, 4, 5]
    truth = [0, 1, 2, 3, 4, 5, 7, 9, 11, 13, 15, 17]
    gt = GroundTruth([frozenset({t}) for t in truth])
    templates = list(truth)
    templates[6], templates[7], templates[10] = 30, 31, 20
    accepted = [True] * 12
    accepted[7] = False
    local = np.ones(40)
    local[14:18] = 0.05
    featureless = featureless_frames(gt, local, 0.25)
    assert np.flatnonzero(featureless).tolist() == [10, 11]
    rows = {r['group']: r for r in breakdown(templates, [True] * 12, accepted, gt, speed,
                                             featureless)}
    assert rows['speed 1x']['recall_at_1'] == 1.0
    assert rows['speed 2x']['recall_at_1'] == pytest.approx(3 / 6)
    # frames 0-2 and 6-8 (all textured): 6 frames, 2 wrong (6 and 7), one of them accepted
    since = rows['0-2 frames since a speed change, textured place']
    assert (since['n_frames'], since['n_correct']) == (6, 4)
    assert (since['n_accepted'], since['n_accepted_wrong']) == (5, 1)
    # frames 3-5 and 9 (10 and 11 are featureless): all right
    later = rows['3-7 frames since a speed change, textured place']
    assert (later['n_frames'], later['recall_at_1']) == (4, 1.0)
    assert rows['featureless place']['recall_at_1'] == pytest.approx(1 / 2)
    assert rows['textured place']['recall_at_1'] == pytest.approx(8 / 10)
    # without the mask the buckets take every frame
    rows = {r['group']: r for r in breakdown(templates, [True] * 12, accepted, gt, speed)}
    assert rows['3-7 frames since a speed change']['recall_at_1'] == pytest.approx(5 / 6)
    # one speed all along: no rows by frames since a change; no mask: no place rows
    rows = {r['group'] for r in breakdown(templates, [True] * 12, accepted, gt,
                                          np.full(12, 2.0))}
    assert rows == {'speed 2x'}
    # a profile carries its speed per frame, a stride its constant one
    p = profile('mixed', 300)
    assert p.speed.shape == p.source.shape and set(p.speed.tolist()) == {0, 0.5, 1, 2, 3}
    assert np.array_equal(np.diff(p.source)[p.speed[:-1] == 2], np.full(
        int((p.speed[:-1] == 2).sum()), 2))
    assert query_stride(10, 3).speed.tolist() == [3.0] * 4

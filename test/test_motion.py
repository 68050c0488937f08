"""The view-change motion cue of the velocity-state model (``core/sequence/motion.py``)."""

from __future__ import annotations

import numpy as np
import pytest

from mpf_ros.core.sequence import motion
from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.core.sequence.engine import MAP_STEPS, VIEW_CHANGE, run_batch
from mpf_ros.core.errors import ConfigError
from mpf_ros.core.sequence.hmm import SpeedFilter
from experiments.ablation import query_distances
from mpf_ros.tools.evaluate import run_on_descriptors


def test_view_change_is_measured_in_map_steps():
    rng = np.random.default_rng(0)
    templates = rng.integers(0, 256, (30, 64), dtype=np.uint8)
    step = motion.map_step(templates)
    neighbours = [motion.sad_distance(templates[k], templates[k + 1]) for k in range(29)]
    assert step == pytest.approx(np.median(neighbours))
    vc = motion.ViewChange(templates)
    assert np.isnan(vc.update(templates[3]))          # nothing to compare the first frame with
    assert vc.update(templates[3]) == 0.0             # the same view again: a stop
    assert vc.update(templates[4]) == pytest.approx(neighbours[3] / step)  # one template on
    vc.reset()
    assert np.isnan(vc.update(templates[9]))
    # no scale to measure against: one template, or identical neighbours
    assert np.isnan(motion.map_step(templates[:1]))
    assert np.isnan(motion.ViewChange(np.zeros((5, 8), np.uint8)).update(templates[0, :8]))
    assert np.all(np.isnan(motion.view_changes(templates[:1], templates[:3])))


def test_stop_cost_ramp():
    assert motion.stop_cost(2.0, 0.0) == 0.0
    assert motion.stop_cost(2.0, motion.FREE) == 0.0
    assert motion.stop_cost(2.0, (motion.FREE + motion.FULL) / 2) == pytest.approx(1.0)
    assert motion.FREE >= 1.0  # a stopped camera whose view changed by up to a map step pays 0
    assert motion.stop_cost(2.0, 1.0) == 0.0
    assert motion.stop_cost(2.0, motion.FULL) == 2.0
    assert motion.stop_cost(2.0, 3.0) == 2.0
    assert motion.stop_cost(2.0, None) == 0.0
    assert motion.stop_cost(2.0, float('nan')) == 0.0
    assert motion.stop_cost(0.0, 1.0) == 0.0


def _route(n_frames, n=60, blank=(), sink=21, stop=()):
    """Emissions of a robot at template t (or held at a stop), with a stretch of ``blank``
    frames in which every template scores -1 but ``sink``, -0.5: the tunnel's first template,
    which matches the dark frames a little better than the rest of the tunnel does."""
    cols, truth, pos = [], [], 0
    for t in range(n_frames):
        if t > 0 and t not in stop:
            pos += 1
        col = np.full(n, -3.0)
        if t in blank:
            col[:] = -1.0
            col[sink] = -0.5
        else:
            col[pos] = 0.0
        cols.append(col)
        truth.append(pos)
    return cols, truth


def _follow(cols, changes, cost):
    f = SpeedFilter(60, (0.0, 0.5, 1.0, 1.5, 2.0, 3.0), 5, 2.0, 1.0, 0.95, 0.001, 20)
    out = []
    for col, vc in zip(cols, changes):
        f.step(col, motion.stop_cost(cost, vc))
        out.append(int(np.argmax(f.final())))
    return out


def test_a_changing_view_keeps_the_filter_moving_through_a_blank_stretch():
    """Without the cue the filter sits on the blank template while the robot drives on (the
    stationary state picks the one template that matches the run of similar frames best);
    with it, the view changes, so standing still is charged and the filter coasts."""
    blank = range(21, 35)
    cols, truth = _route(40, blank=blank)
    moving = [motion.FULL] * 40  # the view changed by more than a map step every frame
    without = _follow(cols, moving, 0.0)
    with_cue = _follow(cols, moving, 2.0)
    assert without[34] == 21 and truth[34] == 34     # stuck at the tunnel's entrance
    assert abs(with_cue[34] - truth[34]) <= 1        # dead reckoning through the tunnel
    assert [abs(a - b) <= 1 for a, b in zip(with_cue, truth)] == [True] * 40


def test_a_still_view_costs_a_stopped_robot_nothing():
    stop = range(20, 35)
    cols, truth = _route(40, stop=stop)
    changes = [0.0 if t in stop else 1.0 for t in range(40)]
    assert _follow(cols, changes, 2.0) == _follow(cols, changes, 0.0)
    assert _follow(cols, changes, 2.0)[34] == truth[34] == 19


def test_the_cue_reaches_the_engine_the_same_way_on_every_path(demo_stores):
    """``evaluate`` (the Localizer, as the node runs it) and ``sweep`` / ``ablation``
    (precomputed distances with ``VIEW_CHANGE``) give the same answers; without the cue
    they differ somewhere, so the cue is really used. The engine alone: verification, which
    needs the frames' cells, off."""
    ref, query = demo_stores
    cfg = engine_config_from_preset('robust', verify=False)
    assert cfg.stop_view_cost > 0
    live = run_on_descriptors(ref, query, cfg).results
    dist = query_distances(ref, query)
    assert dist[VIEW_CHANGE].shape == (query.n_templates,)
    batch = run_batch(dist, cfg)
    assert [r.template for r in live] == [r.template for r in batch]
    assert np.allclose([r.confidence for r in live], [r.confidence for r in batch],
                       equal_nan=True)
    # the map's changes over steps of 1 .. v_max templates, the first row its local steps
    assert dist[MAP_STEPS].shape == (cfg.v_max, ref.n_templates)
    np.testing.assert_array_equal(dist[MAP_STEPS][0], motion.store_local_steps(ref))
    off = run_batch(dist, cfg.replace(stop_view_cost=0.0, view_evidence=False,
                                      move_view_cost=0.0))
    assert [r.confidence for r in off] != [r.confidence for r in batch]
    # each part of the cue is used: turning one off changes the answers too
    for part in ({'stop_view_cost': 0.0}, {'view_evidence': False}, {'move_view_cost': 0.0}):
        other = run_batch(dist, cfg.replace(**part))
        assert [r.confidence for r in other] != [r.confidence for r in batch], part


def test_bad_stop_view_cost_is_refused():
    with pytest.raises(ConfigError, match='stop_view_cost: expected >= 0'):
        engine_config_from_preset('robust', stop_view_cost=-1.0)
    with pytest.raises(ConfigError, match='move_view_cost: expected >= 0'):
        engine_config_from_preset('robust', move_view_cost=-1.0)
    with pytest.raises(ConfigError, match='view_evidence: expected true or false'):
        engine_config_from_preset('robust', view_evidence='yes')
    paper = engine_config_from_preset('paper')
    assert paper.stop_view_cost == 0.0 and paper.move_view_cost == 0.0
    assert not paper.view_evidence and not motion.uses_view(paper)


def test_evidence_weight_and_local_steps():
    assert motion.evidence_weight(None) == 1.0
    assert motion.evidence_weight(float('nan')) == 1.0   # the first frame counts in full
    assert motion.evidence_weight(0.0) == 0.0            # the same view again adds nothing
    assert motion.evidence_weight(0.5) == 0.5            # half a template's worth of view
    assert motion.evidence_weight(3.0) == 1.0            # at most one frame's worth
    # a map whose neighbours differ by 2, 2, 0 (two identical templates), 4 grey levels
    t = np.array([[0], [2], [4], [4], [8]], np.uint8)
    adjacent = motion.adjacent_distances(t)
    assert adjacent.tolist() == [2.0, 2.0, 0.0, 4.0]
    vc = motion.ViewChange(t)
    assert vc.step == 2.0
    assert vc.local.tolist() == [1.0, 1.0, 1.0, 2.0, 2.0]  # larger neighbour distance / step
    # the moving states pay in full for a still view, nothing from a quarter local step on
    cost = motion.move_cost(2.0, 0.0, vc.local)
    assert cost.tolist() == [2.0] * 5
    cost = motion.move_cost(2.0, 0.25, vc.local)
    assert cost.tolist() == [0.0, 0.0, 0.0, 1.0, 1.0]
    assert motion.move_cost(2.0, 0.5, vc.local).tolist() == [0.0] * 5
    assert motion.move_cost(2.0, 0.0, np.array([0.0, np.nan])).tolist() == [0.0, 0.0]
    assert motion.move_cost(2.0, 0.1, vc.local, np.array([3])).shape == (1,)
    assert motion.move_cost(0.0, 0.0, vc.local) is None
    assert motion.move_cost(2.0, float('nan'), vc.local) is None
    assert motion.move_cost(2.0, 0.0, None) is None
    # the shortcut for a frame that charges no template gives what the full pass gives
    ceiling = motion.local_ceiling(vc.local)
    assert ceiling == 2.0 and motion.local_ceiling(np.array([np.nan])) == 0.0
    assert motion.move_cost(2.0, 0.5, vc.local, ceiling=ceiling) is None
    assert motion.move_cost(2.0, 0.25, vc.local, ceiling=ceiling).tolist() == \
        [0.0, 0.0, 0.0, 1.0, 1.0]


def _stop_route(stop=range(20, 60), n=60, lure=45):
    """A robot that drives to template 19, stands there for 40 frames (twice the 20-frame
    memory) and drives on. The view at the stop matches template 19 (-1) a little worse than
    it matches ``lure`` (-0.5): a place that looks like another one further on."""
    cols, truth, changes, pos = [], [], [], 0
    for t in range(stop.stop + 10):
        if t > 0 and t not in stop:
            pos += 1
        col = np.full(n, -3.0)
        if t in stop:
            col[pos], col[lure] = -1.0, -0.5
        else:
            col[pos] = 0.0
        cols.append(col)
        truth.append(pos)
        changes.append(0.02 if t in stop else 1.0)  # sensor noise only while stopped
    return cols, truth, changes


def _follow_view(cols, changes, evidence, move):
    f = SpeedFilter(60, (0.0, 0.5, 1.0, 1.5, 2.0, 3.0), 5, 2.0, 1.0, 0.95, 0.001, 20)
    local = np.ones(60)  # a textured map: every template a map step from its neighbours
    out = []
    for col, vc in zip(cols, changes):
        f.step(col, motion.stop_cost(2.0, vc), motion.evidence_weight(vc) if evidence else 1.0,
               motion.move_cost(move, vc, local))
        out.append(int(np.argmax(f.final())))
    return out


def test_a_long_stop_is_remembered_by_evidence_and_the_still_view():
    """Without the cue's evidence weighting, 40 frames of one view fill the 20-frame memory
    and the filter jumps to the template that matches that view best; with the weighting but
    without the moving states' charge, nothing argues against driving on and the path coasts
    through the stop; with both the filter stays at the stop and follows the robot after."""
    cols, truth, changes = _stop_route()
    plain = _follow_view(cols, changes, False, 0.0)
    coast = _follow_view(cols, changes, True, 0.0)
    both = _follow_view(cols, changes, True, 2.0)
    assert truth[59] == 19
    assert plain[59] == 45                       # lured away during the long stop
    assert coast[59] > 25                        # drove on in the filter, not in the world
    assert all(abs(b - t) <= 1 for b, t in zip(both[5:], truth[5:]))


def test_the_localizer_says_what_the_cue_does(demo_stores):
    from mpf_ros.core.localizer import Localizer
    ref, _ = demo_stores
    on = Localizer(ref, engine_config_from_preset('robust'), load_extractor=False).view_cue()
    assert on.startswith('on (') and 'map step' in on
    fast = Localizer(ref, engine_config_from_preset('robust'), load_extractor=False,
                     search='fast').view_cue()
    assert fast.startswith('on (')
    no_sad = Localizer(ref, engine_config_from_preset('robust', methods='hog,cnn'),
                       load_extractor=False).view_cue()
    assert no_sad.startswith('unavailable') and 'sad' in no_sad
    assert Localizer(ref, engine_config_from_preset('paper'), load_extractor=False
                     ).view_cue() == 'off'


def test_a_still_view_in_a_tunnel_is_driven_through():
    """A blank stretch also shows a still view, but there the map's templates look alike as
    well (small local steps), so the moving states are not charged, and the blank frames'
    evidence counts for little: the filter dead-reckons through on the speed from before."""
    blank = range(21, 35)
    cols, truth = _route(40, blank=blank)
    changes = [0.03 if t in blank else 1.0 for t in range(40)]
    local = np.ones(60)
    local[20:36] = 0.05   # the tunnel's templates differ by noise only
    f = SpeedFilter(60, (0.0, 0.5, 1.0, 1.5, 2.0, 3.0), 5, 2.0, 1.0, 0.95, 0.001, 20)
    out = []
    for col, vc in zip(cols, changes):
        f.step(col, motion.stop_cost(2.0, vc), motion.evidence_weight(vc),
               motion.move_cost(2.0, vc, local))
        out.append(int(np.argmax(f.final())))
    assert [abs(a - b) <= 1 for a, b in zip(out, truth)] == [True] * 40
    # the same still view where the map is textured reads as a stop: the filter halts
    f.reset()
    halted = []
    for col, vc in zip(cols, changes):
        f.step(col, motion.stop_cost(2.0, vc), motion.evidence_weight(vc),
               motion.move_cost(2.0, vc, np.ones(60)))
        halted.append(int(np.argmax(f.final())))
    assert halted[34] < 25 and truth[34] == 34


def test_span_steps_measure_the_change_over_each_step_size():
    # neighbours differ by 2, 2, 0 (two identical templates), 4 grey levels; step 2
    t = np.array([[0], [2], [4], [4], [8]], np.uint8)
    far = motion.span_distances(t, 3)
    assert far.shape == (3, 5) and np.isnan(far[:, 0]).all()
    assert far[0, 1:].tolist() == motion.adjacent_distances(t).tolist()
    assert far[1, 2:].tolist() == [4.0, 2.0, 4.0] and np.isnan(far[1, :2]).all()
    assert far[2, 3:].tolist() == [4.0, 6.0]
    # read in chunks, the same values (the rows before each chunk are read with it)
    rng = np.random.default_rng(1)
    big = rng.integers(0, 256, (50, 16), dtype=np.uint8)
    np.testing.assert_array_equal(motion.span_distances(big, 5, chunk=7),
                                  motion.span_distances(big, 5))
    vc = motion.ViewChange(t, spans=3)
    assert vc.spans.shape == (3, 5) and vc.map_steps is vc.spans
    assert vc.spans[0].tolist() == vc.local.tolist() == [1.0, 1.0, 1.0, 2.0, 2.0]
    assert vc.spans[1].tolist() == [1.0, 1.0, 2.0, 2.0, 2.0]  # max(local, |t[k] - t[k-2]| / 2)
    assert vc.spans[2].tolist() == [1.0, 1.0, 1.0, 2.0, 3.0]
    assert vc.ceiling == 3.0
    assert motion.ViewChange(t).spans is None and motion.ViewChange(t).map_steps is not None
    # the charges per step size: a still view charges every row in full, a quarter of a
    # local step only the rows whose change is larger
    assert motion.move_cost(2.0, 0.0, vc.spans).tolist() == [[2.0] * 5] * 3
    cost = motion.move_cost(2.0, 0.5, vc.spans)
    assert cost.tolist()[0] == [0.0] * 5
    assert cost.tolist()[2] == [0.0, 0.0, 0.0, 0.0, pytest.approx(2.0 / 3.0)]
    assert motion.move_cost(2.0, 0.1, vc.spans, np.array([4])).shape == (3, 1)
    cfg = engine_config_from_preset('robust')
    assert cfg.move_view_span and motion.span_count(cfg) == cfg.v_max
    assert motion.span_count(cfg.replace(move_view_span=False)) == 0
    with pytest.raises(ConfigError, match='move_view_span: expected true or false'):
        engine_config_from_preset('robust', move_view_span='yes')


def _station_map(n=70, wait=range(23, 41), seed=3):
    """SAD descriptors of a map whose robot waited at a station: templates 22 .. 40 are
    one view (``wait`` repeats template 22), the rest are distinct views."""
    rng = np.random.default_rng(seed)
    t = rng.integers(0, 256, (n, 64), dtype=np.uint8)
    t[list(wait)] = t[22]
    return t


@pytest.mark.parametrize('spans', [False, True])
def test_a_stop_before_a_station_is_not_coasted_into_it(spans):
    """A robot at twice the mapping speed stops at template 20, two templates before the
    stretch where the mapping robot waited. The stopped frames add no evidence (their
    weight is 0), and inside the stretch the map does not change, so a moving state there
    pays no still-view charge against the local steps: a path coasts on from 20 into the
    station at the speed it had. Against what the map changes over the state's own step
    (``move_view_span``), the step from 20 into the stretch is charged, and the path stays
    at the stop."""
    tmpl = _station_map()
    vc = motion.ViewChange(tmpl, spans=5 if spans else 0)
    f = SpeedFilter(70, (0.0, 0.5, 1.0, 1.5, 2.0, 3.0), 5, 2.0, 1.0, 0.95, 0.001, 20)
    out = []
    for t in range(25):
        pos = min(2 * t, 20)
        col = np.full(70, -3.0)
        col[pos] = 0.0
        col[22:41] = -3.0 if pos < 22 else 0.0
        stopped = 2 * t > 20
        change = 0.0 if stopped else 2.0
        f.step(col, 0.0, motion.evidence_weight(change),
               motion.move_cost(2.0, change, vc.map_steps, ceiling=vc.ceiling))
        out.append(int(np.argmax(f.final())))
    assert out[:11] == list(range(0, 21, 2))   # followed at 2x up to the stop
    if spans:
        assert all(abs(k - 20) <= 1 for k in out[11:]), out
    else:
        assert max(out[11:]) >= 23, out           # coasted into the station

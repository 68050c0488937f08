"""The view-change motion cue of the velocity-state model (``core/motion.py``, issue 7)."""

from __future__ import annotations

import numpy as np
import pytest

from mpf_ros.core import motion
from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.core.engine import VIEW_CHANGE, run_batch
from mpf_ros.core.errors import ConfigError
from mpf_ros.core.hmm import SpeedFilter
from mpf_ros.tools.ablation import query_distances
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
    they differ somewhere, so the cue is really used."""
    ref, query = demo_stores
    cfg = engine_config_from_preset('robust')
    assert cfg.stop_view_cost > 0
    live = run_on_descriptors(ref, query, cfg).results
    dist = query_distances(ref, query)
    assert dist[VIEW_CHANGE].shape == (query.n_templates,)
    batch = run_batch(dist, cfg)
    assert [r.template for r in live] == [r.template for r in batch]
    assert np.allclose([r.confidence for r in live], [r.confidence for r in batch],
                       equal_nan=True)
    off = run_batch(dist, cfg.replace(stop_view_cost=0.0))
    assert [r.confidence for r in off] != [r.confidence for r in batch]


def test_bad_stop_view_cost_is_refused():
    with pytest.raises(ConfigError, match='stop_view_cost: expected >= 0'):
        engine_config_from_preset('robust', stop_view_cost=-1.0)
    assert engine_config_from_preset('paper').stop_view_cost == 0.0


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

"""Frames missing from a camera stream, by the images' stamps (``mpf_ros.ros.stamp_gaps``,
no ROS needed)."""

from __future__ import annotations

import numpy as np
import pytest

from mpf_ros.ros.stamp_gaps import StampGaps


def _feed(gaps: StampGaps, stamps) -> list[int]:
    return [gaps.update(float(s)) for s in stamps]


def test_a_steady_camera_with_jitter_misses_nothing():
    rng = np.random.default_rng(0)
    stamps = 100.0 + np.arange(300) / 20.0 + rng.uniform(-0.01, 0.01, 300)  # 20 Hz, +-10 ms
    g = StampGaps()
    assert sum(_feed(g, stamps)) == 0
    assert g.missing == 0 and g.gaps == 0 and g.backwards == 0
    assert g.period == pytest.approx(0.05, abs=0.002)


def test_gaps_count_the_frames_that_did_not_arrive():
    frames = [i for i in range(60) if i not in (20, 40, 41, 42)]  # 1 and 3 frames missing
    g = StampGaps()
    got = _feed(g, 5.0 + np.array(frames) / 10.0)
    assert g.missing == 4 and g.gaps == 2
    # confirmed by the image after the gap's (which came on time)
    assert got[frames.index(22)] == 1 and got[frames.index(44)] == 3
    assert sum(got) == 4


def test_a_late_image_that_the_stream_catches_up_on_lost_nothing():
    # a publisher held up for 0.6 of a period, then back on its schedule; a stall of three
    # periods whose queued images then arrive in a burst
    base = list(np.arange(20) / 10.0)
    late = base + [2.06, 2.1, 2.2, 2.3, 2.4]
    burst = late + [2.7, 2.701, 2.702, 2.8, 2.9, 3.0]
    g = StampGaps()
    _feed(g, burst)
    assert g.missing == 0 and g.gaps == 0


def test_nothing_is_counted_before_the_period_is_known():
    # the first intervals set the period; a gap among them is not guessed at
    g = StampGaps(min_intervals=5)
    _feed(g, [1.0, 1.1, 1.4, 1.5, 1.6, 1.7, 1.8])
    assert g.missing == 0
    _feed(g, [2.1, 2.2])  # now 0.1 s is the period: 2 frames missing, confirmed by 2.2
    assert g.missing == 2 and g.gaps == 1


def test_a_camera_that_changes_its_rate_is_followed():
    first = np.arange(100) / 20.0  # 20 Hz, then 10 Hz for good
    then = first[-1] + np.arange(1, 201) / 10.0
    g = StampGaps(window=50)
    got = _feed(g, np.r_[first, then])
    assert g.missing > 0  # the change itself looks like missing frames at first
    assert sum(got[-150:]) == 0  # but the new period takes over within half the window


def test_unset_and_backwards_stamps_are_not_intervals():
    g = StampGaps()
    assert _feed(g, [0.0] * 20) == [0] * 20  # a driver that leaves stamps at 0
    _feed(g, [10.0, 10.1, 10.2, 10.3, 10.4, 10.5, 10.6, 10.3, 10.7, 10.8])
    assert g.backwards == 1 and g.missing == 0
    assert g.update(float('nan')) == 0


def test_bad_window_is_refused():
    with pytest.raises(ValueError, match='window'):
        StampGaps(window=0)

"""The speed and stop protocol of ``evaluate``: a query robot that drives at another speed than
the mapping robot, stops, or changes speed within one traverse, simulated from a recorded pair
of traverses, with the ground truth carried along.

* ``query_stride(K)``: every K-th query frame (a robot K times faster, or a camera at 1/K of
  the map's frame rate).
* ``reference_stride(K)``: a map of every K-th reference frame (the robot 1/K as fast as the
  map's: it sees each template for K frames).
* ``profile(NAME)``: a named, deterministic speed profile. The robot's position along the
  query traverse advances by ``v`` frames per output frame, segment by segment (``v`` in
  ``{0, 0.5, 1, 2, 3}``); an output frame shows the query frame at ``floor(position)``. When that
  is the frame of the previous output (a stop, or half speed), the frame is repeated with fresh
  sensor noise (``imageops.sensor_noise``), as a stationary camera would deliver it.

The ground truth of an output frame is that of its source frame; for a strided map, template
``r`` stands for reference frame ``r * K``, and counts as correct when a correct reference frame
is within ``K / 2`` frames of it (the map's own resolution).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpf_ros.core.errors import ConfigError
from mpf_ros.core.metrics import GroundTruth

#: Named profiles: ``(speed in query frames per output frame, number of output frames)``
#: segments, cycled until the query traverse ends.
PROFILES: dict[str, tuple[tuple[float, int], ...]] = {
    # strides 1-3, half speed and short stops within one traverse
    'mixed': ((1, 30), (2, 25), (3, 20), (0, 8), (1, 20), (0.5, 20), (2, 20), (0, 4), (3, 15)),
    # long stops between stretches at the mapping speed and twice it
    'stop-and-go': ((1, 40), (0, 25), (2, 30), (0, 40), (1, 20)),
    # a smooth ramp from half speed to three times the mapping speed and back
    'ramp': ((0.5, 20), (1, 25), (2, 25), (3, 25), (2, 25), (1, 25)),
}


@dataclass(frozen=True)
class QuerySchedule:
    """Which query frame each output frame shows, and whether it is a noisy repeat."""

    source: np.ndarray   # (T,) int, index into the query traverse
    repeat: np.ndarray   # (T,) bool, same source as the previous output frame
    name: str

    def __len__(self) -> int:
        return int(self.source.shape[0])


def query_stride(n_query: int, k: int) -> QuerySchedule:
    if k < 1:
        raise ConfigError(f'query stride: expected an integer >= 1, got {k}')
    src = np.arange(0, n_query, k, dtype=np.int64)
    return QuerySchedule(src, np.zeros(src.shape, bool), f'query stride {k}')


def profile(name: str, n_query: int) -> QuerySchedule:
    """The output frames of profile ``name`` over a query traverse of ``n_query`` frames."""
    if name not in PROFILES:
        raise ConfigError(f'speed profile: expected one of {sorted(PROFILES)}, got {name!r}')
    if n_query < 1:
        raise ConfigError('speed profile: the query traverse is empty')
    segments = PROFILES[name]
    if all(v == 0 for v, _ in segments):
        raise ConfigError(f'speed profile {name!r} never moves')
    pos, src = 0.0, []
    while True:
        for v, count in segments:
            for _ in range(count):
                i = int(np.floor(pos + 1e-9))
                if i >= n_query:
                    s = np.asarray(src, dtype=np.int64)
                    rep = np.r_[False, s[1:] == s[:-1]] if s.size else np.zeros(0, bool)
                    return QuerySchedule(s, rep, f'profile {name}')
                src.append(i)
                pos += v


def schedule_ground_truth(gt: GroundTruth, schedule: QuerySchedule) -> GroundTruth:
    return GroundTruth([gt.sets[int(i)] if i < len(gt.sets) else frozenset()
                        for i in schedule.source])


def reference_stride_ground_truth(gt: GroundTruth, k: int, n_ref: int) -> GroundTruth:
    """Ground truth against a map of every ``k``-th of ``n_ref`` reference frames."""
    if k < 1:
        raise ConfigError(f'reference stride: expected an integer >= 1, got {k}')
    if k == 1:
        return gt
    n_new = (n_ref + k - 1) // k
    half = k / 2.0
    out = []
    for s in gt.sets:
        new = set()
        for j in s:
            for r in (j // k, j // k + 1):
                if r < n_new and abs(r * k - j) <= half:
                    new.add(r)
        out.append(frozenset(new))
    return GroundTruth(out)


def keyframe_ground_truth(gt: GroundTruth, rows, n_ref: int) -> GroundTruth:
    """Ground truth against a map of the reference frames ``rows`` (increasing) of ``n_ref``:
    kept template ``j`` stands for the frames it replaced, ``rows[j]`` up to the next kept
    one, so a query is right on ``j`` when one of those frames is right."""
    rows = np.asarray(rows, int)
    owner = np.searchsorted(rows, np.arange(n_ref), side='right') - 1  # frame -> template
    return GroundTruth([frozenset(int(owner[r]) for r in s if 0 <= r < n_ref and owner[r] >= 0)
                        for s in gt.sets])


def check_stride(name: str, value) -> int:
    """A stride from the command line or a parameter: an integer >= 1, else ``ConfigError``."""
    try:
        k = int(value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f'{name}: expected an integer >= 1, got {value!r}') from err
    if k != value or k < 1:
        raise ConfigError(f'{name}: expected an integer >= 1, got {value!r}')
    return k

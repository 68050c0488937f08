"""The speed and stop protocol of ``evaluate``: a query robot that drives at another speed than
the mapping robot, stops, or changes speed within one traverse, simulated from a recorded pair
of traverses, with the ground truth carried along.

* ``query_stride(K)``: every K-th query frame (a robot K times faster, or a camera at 1/K of
  the map's frame rate).
* ``reference_stride(K)``: a map of every K-th reference frame (the robot 1/K as fast as the
  map's: it sees each template for K frames).
* ``profile(NAME)``: a named, deterministic speed profile. The robot's position along the
  query traverse advances by ``v`` frames per output frame, segment by segment (``v`` from 0
  to 4, between and beyond the robust preset's speed classes); an output frame shows the query frame at ``floor(position)``. When that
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
from mpf_ros.core.eval.metrics import GroundTruth

#: Named profiles: ``(speed in query frames per output frame, number of output frames)``
#: segments, cycled until the query traverse ends.
PROFILES: dict[str, tuple[tuple[float, int], ...]] = {
    # strides 1-3, half speed and short stops within one traverse
    'mixed': ((1, 30), (2, 25), (3, 20), (0, 8), (1, 20), (0.5, 20), (2, 20), (0, 4), (3, 15)),
    # long stops between stretches at the mapping speed and twice it
    'stop-and-go': ((1, 40), (0, 25), (2, 30), (0, 40), (1, 20)),
    # a smooth ramp from half speed to three times the mapping speed and back
    'ramp': ((0.5, 20), (1, 25), (2, 25), (3, 25), (2, 25), (1, 25)),
    # constant speeds between and beyond the robust preset's speed classes
    'speed-0.75': ((0.75, 1000),),
    'speed-1.25': ((1.25, 1000),),
    'speed-2.5': ((2.5, 1000),),
    'speed-4': ((4, 1000),),
    # a continuous ramp, 0.5 -> 4 -> 0.5 times the mapping speed in steps of 0.25 every 3
    # frames: speeds that no class matches for more than a few frames
    'ramp-smooth': tuple((0.5 + 0.25 * i, 3) for i in range(15)) +
    tuple((4.0 - 0.25 * i, 3) for i in range(1, 15)),
}


@dataclass(frozen=True)
class QuerySchedule:
    """Which query frame each output frame shows, and whether it is a noisy repeat."""

    source: np.ndarray   # (T,) int, index into the query traverse
    repeat: np.ndarray   # (T,) bool, same source as the previous output frame
    name: str
    #: (T,) float, the robot's speed at each output frame in query frames per output frame
    #: (the profile segment's, or the stride); None where the schedule has no speed (key
    #: frames chosen by view change)
    speed: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.source.shape[0])


def query_stride(n_query: int, k: int) -> QuerySchedule:
    if k < 1:
        raise ConfigError(f'query stride: expected an integer >= 1, got {k}')
    src = np.arange(0, n_query, k, dtype=np.int64)
    return QuerySchedule(src, np.zeros(src.shape, bool), f'query stride {k}',
                         np.full(src.shape, float(k)))


def profile(name: str, n_query: int) -> QuerySchedule:
    """The output frames of profile ``name`` over a query traverse of ``n_query`` frames."""
    if name not in PROFILES:
        raise ConfigError(f'speed profile: expected one of {sorted(PROFILES)}, got {name!r}')
    if n_query < 1:
        raise ConfigError('speed profile: the query traverse is empty')
    segments = PROFILES[name]
    if all(v == 0 for v, _ in segments):
        raise ConfigError(f'speed profile {name!r} never moves')
    pos, src, speed = 0.0, [], []
    while True:
        for v, count in segments:
            for _ in range(count):
                i = int(np.floor(pos + 1e-9))
                if i >= n_query:
                    s = np.asarray(src, dtype=np.int64)
                    rep = np.r_[False, s[1:] == s[:-1]] if s.size else np.zeros(0, bool)
                    return QuerySchedule(s, rep, f'profile {name}',
                                         np.asarray(speed, dtype=np.float64))
                src.append(i)
                speed.append(float(v))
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


#: Buckets of ``frames_since_change`` in ``breakdown``: the first frames at a new speed, the
#: next few, and the rest.
SINCE_CHANGE_BUCKETS = ((0, 2), (3, 7), (8, None))


def frames_since_change(speed: np.ndarray) -> np.ndarray:
    """``(T,)`` int: how many frames ago the robot's speed last changed (0 at the first frame
    of a new speed; the traverse's first segment counts from its start)."""
    v = np.asarray(speed, dtype=np.float64)
    out = np.zeros(v.shape, dtype=np.int64)
    for t in range(1, v.size):
        out[t] = 0 if v[t] != v[t - 1] else out[t - 1] + 1
    return out


def featureless_frames(gt: GroundTruth, local: np.ndarray, below: float) -> np.ndarray:
    """``(T,)`` bool: the frames whose every correct template lies where the map changes by
    less than ``below`` of its median step (``motion.local_steps``: a tunnel, a black
    frame, a blank wall), so that neither the view nor the map can tell a stop from driving
    on there. False for a frame without a correct template."""
    loc = np.asarray(local, dtype=np.float64)
    return np.array([bool(s) and all(0 <= j < loc.size and np.isfinite(loc[j]) and
                                     loc[j] < below for j in s) for s in gt.sets], bool)


def breakdown(templates, localized, accepted, gt: GroundTruth, speed: np.ndarray | None,
              featureless: np.ndarray | None = None) -> list[dict]:
    """R@1 and the ``accepted`` flags of one run by group of frames: by the robot's speed
    (``speed``: times the mapping speed, per frame), by frames since its last speed change
    (``SINCE_CHANGE_BUCKETS``; on textured places only when ``featureless`` is given) and,
    given ``featureless`` (``featureless_frames``), on featureless and textured places.
    Each row: ``group``, ``n_frames``, ``n_with_match``, ``n_correct``, ``recall_at_1``
    (over the frames with a correct template; None where there is none), ``n_accepted``,
    ``n_accepted_wrong``. Where the R@1 of a run with speed changes is lost: a causal
    filter takes a frame or more to follow a new speed."""
    n = len(templates)
    correct = np.array([bool(ok) and gt.correct(i, int(t))
                        for i, (t, ok) in enumerate(zip(templates, localized))], bool)
    has = np.array([gt.has_match(i) for i in range(n)], bool)
    acc = np.array([bool(ok) and bool(a) for ok, a in zip(localized, accepted)], bool)
    groups: list[tuple[str, np.ndarray]] = []
    f = None
    if featureless is not None and len(featureless) == n:
        f = np.asarray(featureless, bool)
    if speed is not None and len(speed) == n:
        v = np.asarray(speed, dtype=np.float64)
        for x in np.unique(v):
            groups.append((f'speed {x:g}x', v == x))
        since = frames_since_change(v)
        if np.any(since[1:] == 0):  # the speed changes within the traverse
            # on textured places only, where the mask is known: featureless ones are lost
            # whatever the speed does, and have their own row
            where = np.ones(n, bool) if f is None else ~f
            tail = '' if f is None else ', textured place'
            for lo, hi in SINCE_CHANGE_BUCKETS:
                mask = since >= lo if hi is None else (since >= lo) & (since <= hi)
                label = f'{lo}+ frames since a speed change' if hi is None else \
                    f'{lo}-{hi} frames since a speed change'
                groups.append((label + tail, mask & where))
    if f is not None:
        groups.append(('featureless place', f))
        groups.append(('textured place', ~f & has))
    rows = []
    for label, mask in groups:
        m = np.asarray(mask, bool)
        k = int((m & has).sum())
        rows.append({'group': label, 'n_frames': int(m.sum()), 'n_with_match': k,
                     'n_correct': int((correct & m & has).sum()),
                     'recall_at_1': float((correct & m & has).sum() / k) if k else None,
                     'n_accepted': int((acc & m).sum()),
                     'n_accepted_wrong': int((acc & m & ~correct).sum())})
    return rows

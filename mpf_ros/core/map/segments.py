"""Where a map is continuous: its templates as a list of segments, each a stretch of the route
recorded in one go, in which neighbouring indices are neighbouring places.

A map built from several recordings, or from one whose recording paused or whose poses jump,
is not one stretch: the template after a boundary is not the place after the one before it.
The sequence model never steps across a boundary as if it were a step along the route (a path
reaches the next segment only by the model's jump, as it reaches any far place), and the
confidence, the interval and verification count only the match's own segment as its
neighbourhood.

ROS-free; numpy only.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

#: A gap between two templates' stamps of more than this many times the map's median stamp
#: interval starts a new segment (the recording paused, or the camera restarted) ...
GAP_FACTOR = 5.0
#: ... and so does a step between their positions of more than this many times the map's
#: median spacing (the poses jump: the route was driven in pieces, or localisation reset).
JUMP_FACTOR = 5.0

#: Why a segment starts where it does (``Segments.reasons``).
REASONS = ('start', 'source', 'stamp gap', 'pose jump', 'removed templates')


class Segments:
    """The segments of a map of ``n`` templates, from the first template of each (``starts``,
    increasing, starting at 0) and why each starts there (``reasons``, one of ``REASONS``).

    ``first[k]`` and ``last[k]`` are the first and last templates of template ``k``'s
    segment."""

    __slots__ = ('n', 'starts', 'reasons', 'first', 'last', '_crossings', '_tree', '_spacing')

    def __init__(self, n: int, starts: Sequence[int] = (0,),
                 reasons: Sequence[str] | None = None) -> None:
        n = int(n)
        s = np.asarray(list(starts), np.int64)
        if n < 1:
            raise ValueError(f'segments: a map of at least one template, got {n}')
        if s.ndim != 1 or s.size == 0 or s[0] != 0 or np.any(np.diff(s) <= 0) or s[-1] >= n:
            raise ValueError(f'segments: expected increasing starts from 0 below {n}, got '
                             f'{s.tolist()}')
        reasons = ['start'] + ['source'] * (s.size - 1) if reasons is None else list(reasons)
        if len(reasons) != s.size or any(r not in REASONS for r in reasons):
            raise ValueError(f'segments: expected one reason per start from {REASONS}, got '
                             f'{reasons}')
        self.n, self.starts, self.reasons = n, s, [str(r) for r in reasons]
        seg = np.zeros(n, np.int64)
        seg[s[1:]] = 1
        seg = np.cumsum(seg)
        ends = np.append(s[1:], n) - 1
        self.first, self.last = s[seg], ends[seg]
        self._crossings: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._tree, self._spacing = None, 0.0

    @classmethod
    def one(cls, n: int) -> 'Segments':
        return cls(n)

    def with_positions(self, positions: np.ndarray | None, kind: str = '') -> 'Segments':
        """These segments, knowing where each template is (x, y in metres or lat, lon), so
        that ``twins`` finds the templates of a place in whichever segment or stretch of the
        route they lie (a map of the route twice, a route that passes a place again).
        Templates without a position have none."""
        out = Segments(self.n, self.starts, self.reasons)
        if positions is None or kind not in ('xy', 'latlon') or self.n < 2:
            return out
        from scipy.spatial import cKDTree
        p = np.asarray(positions, np.float64)
        if kind == 'latlon':
            lat0 = np.radians(np.nanmean(p[:, 0]))
            p = p * np.array([111_320.0, 111_320.0 * np.cos(lat0)])[None, :]
        step = np.hypot(*np.diff(p, axis=0).T)
        inside = self.first[1:] == self.first[:-1]
        good = step[inside & np.isfinite(step) & (step > 0)]
        ok = np.isfinite(p).all(axis=1)
        if good.size == 0 or not ok.any():
            return out
        out._spacing = float(np.median(good))
        out._tree = (cKDTree(p[ok]), np.flatnonzero(ok), p)
        return out

    @property
    def trivial(self) -> bool:
        """One segment, and no positions: neighbouring indices are all there is to places."""
        return self.starts.size == 1 and self._tree is None

    def twins(self, k: int, radius: int, lo: int, hi: int) -> np.ndarray:
        """The templates within ``radius`` places of template ``k`` (``with_positions``:
        within ``radius + 0.5`` median spacings of its position, the reach in metres that
        the radius has in templates along one stretch) other than those of ``lo .. hi``, its
        own stretch (sorted; empty without positions)."""
        if self._tree is None:
            return np.zeros(0, np.int64)
        tree, rows, p = self._tree
        if not np.isfinite(p[int(k)]).all():
            return np.zeros(0, np.int64)
        reach = (int(radius) + 0.5) * self._spacing
        near = rows[np.asarray(tree.query_ball_point(p[int(k)], reach), np.int64)]
        near.sort()
        return near[(near < lo) | (near > hi)]

    def __len__(self) -> int:
        return int(self.starts.size)

    @property
    def single(self) -> bool:
        return self.starts.size == 1

    def bounds(self, k: int) -> tuple[int, int]:
        """``(first, last)`` template of template ``k``'s segment."""
        k = int(k)
        return int(self.first[k]), int(self.last[k])

    def crossings(self, reach: int) -> tuple[np.ndarray, np.ndarray]:
        """``(dest, offset)``: every template within ``reach`` of the start of a segment
        after the first, and how far past that start it lies: the only templates a step of at
        most ``reach`` could enter from the previous segment (``hmm.shifted_max``'s fix-up)."""
        got = self._crossings.get(reach)
        if got is None:
            dest = [k for b in self.starts[1:] for k in range(int(b), min(int(b) + reach + 1,
                                                                           self.n))
                    if self.first[k] == b]
            dest = np.asarray(dest, np.int64)
            got = self._crossings[reach] = (dest, dest - self.first[dest])
        return got

    def same_place(self, a: int, b: int, radius: int) -> bool:
        """Whether templates ``a`` and ``b`` are within ``radius`` places of each other:
        along one segment by index, or anywhere by position (``twins``)."""
        a, b = int(a), int(b)
        if self.first[a] == self.first[b] and abs(a - b) <= radius:
            return True
        if self._tree is None:
            return False
        p = self._tree[2]
        return bool(np.hypot(*(p[a] - p[b])) <= (int(radius) + 0.5) * self._spacing)

    def subset(self, rows: np.ndarray, holes: bool = False) -> 'Segments':
        """The segments of the map made of templates ``rows`` (increasing) of this one: a kept
        template starts a segment where it is the first kept of one; with ``holes``, also
        where templates right before it were left out (a stretch cut out of the route, not
        a map thinned evenly)."""
        rows = np.asarray(rows, np.int64)
        starts, reasons = [0], ['start']
        for i in range(1, rows.size):
            k, j = int(rows[i]), int(rows[i - 1])
            if self.first[k] != self.first[j]:
                starts.append(i)
                reasons.append(self.reasons[int(np.searchsorted(self.starts, self.first[k]))])
            elif holes and j != k - 1:
                starts.append(i)
                reasons.append('removed templates')
        return Segments(rows.size, starts, reasons)

    def to_list(self) -> list[dict]:
        return [{'start': int(s), 'why': r} for s, r in zip(self.starts, self.reasons)]

    @classmethod
    def from_list(cls, n: int, items) -> 'Segments':
        return cls(n, [int(i['start']) for i in items], [str(i['why']) for i in items])

    def describe(self) -> str:
        """One line for logs: how many segments, their lengths and why they start."""
        if self.single:
            return f'1 segment ({self.n} templates)'
        ends = np.append(self.starts[1:], self.n)
        parts = [f'{int(a)}..{int(b) - 1} ({r})' for a, b, r in
                 zip(self.starts, ends, self.reasons)]
        return f'{len(self)} segments: ' + ', '.join(parts)


def recording_gaps(stamps: np.ndarray | None) -> np.ndarray:
    """The frames of a recording (stamps in seconds, in order) that follow a gap of more than
    ``GAP_FACTOR`` times the median interval: the recording paused, or the camera restarted.
    Read over every frame recorded, before any keyframe selection (a robot that stood still
    leaves long intervals between keyframes, not between frames). Stamps of 0 or NaN say
    nothing."""
    if stamps is None:
        return np.zeros(0, np.int64)
    ts = np.asarray(stamps, np.float64)
    if ts.size < 3:
        return np.zeros(0, np.int64)
    dt = np.diff(ts)
    ok = np.isfinite(dt) & (ts[1:] > 0) & (ts[:-1] > 0)
    good = dt[ok & (dt > 0)]
    if good.size < 2:
        return np.zeros(0, np.int64)
    period = float(np.median(good))
    return np.flatnonzero(ok & (dt > GAP_FACTOR * period)) + 1


def find_segments(n: int, positions: np.ndarray | None = None, position_kind: str = '',
                  source_starts: Sequence[int] = (), stamp_gaps: Sequence[int] = ()) -> Segments:
    """The segments of a map of ``n`` templates in recording order: a new one at each start
    of another source (``source_starts``: the first template of each bag or folder after
    the first); where the positions, when the map has them, step by more than
    ``JUMP_FACTOR`` median spacings; and, where it has none, at the templates that follow a
    gap in the recording (``stamp_gaps``, from ``recording_gaps``: positions tell whether
    the robot moved during a gap, stamps alone cannot)."""
    why: dict[int, str] = {int(s): 'source' for s in source_starts if 0 < int(s) < n}
    step = None
    if positions is not None and position_kind in ('xy', 'latlon') and n > 2:
        from mpf_ros.core.map.poses import metric_steps
        step = metric_steps(positions, position_kind)
        ok = np.isfinite(step)
        good = step[ok & (step > 0)]
        if good.size >= 2:
            spacing = float(np.median(good))
            for i in np.flatnonzero(ok & (step > JUMP_FACTOR * spacing)):
                why.setdefault(int(i) + 1, 'pose jump')
        else:
            step = None
    for k in stamp_gaps:
        k = int(k)
        if 0 < k < n and (step is None or not np.isfinite(step[k - 1])):
            why.setdefault(k, 'stamp gap')
    starts = sorted(why)
    return Segments(n, [0] + starts, ['start'] + [why[s] for s in starts])


def segment_of_path(segments: Segments | None, path: Sequence[int]) -> bool:
    """Whether a path stays in one segment (always, without segments)."""
    if segments is None or segments.single or len(path) == 0:
        return True
    f = segments.first[np.asarray(path, np.int64)]
    return bool(np.all(f == f[0]))


def clip_window(segments: Segments | None, centre: int, radius: int, n: int) -> tuple[int, int]:
    """``[centre - radius, centre + radius]`` clipped to the map and to ``centre``'s
    segment."""
    lo, hi = max(0, int(centre) - int(radius)), min(int(n) - 1, int(centre) + int(radius))
    if segments is not None and not segments.single:
        a, b = segments.bounds(centre)
        lo, hi = max(lo, a), min(hi, b)
    return lo, hi

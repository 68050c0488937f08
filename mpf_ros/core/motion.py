"""How much the view changed since the last frame, in units of the map's own step: a motion cue
for the velocity-state model (beyond the paper).

A camera that stands still sees the same view again, up to sensor noise; a camera that moves
one template along the route sees a view about as different as two neighbouring templates of
the map are. ``ViewChange`` measures the SAD distance (patch-normalised 64 x 32, the paper's
SAD descriptor) between the newest query frame and the previous one, divided by the median SAD
distance between neighbouring templates of the map: about 0 for a stopped robot, about 1 for
a robot moving one template per frame, and more for a faster one.

The cue only ever speaks *against standing still*: a view that changed by a template's worth
cannot come from a camera that did not move, but a view that did not change proves nothing (a
tunnel, a blank wall, a featureless field look the same from frame to frame while the robot
drives on). And a stopped camera's view does change somewhat: vibration, sensor noise at
night, a person passing (on the demo route's night camera, standing still, by a median 0.68 and
a 90th percentile of 1.06 map steps; 0.01-0.31 in the datasets' simulated stops). So the
stationary states of the velocity-state model pay nothing while the view changed by up to one
map step, ``stop_view_cost`` (log) in full from 1.5 steps on, and linearly in between
(``stop_cost``): a change of more than a whole template's worth is charged. Without it a
stationary path can pick the one template that best matches a run of similar frames (a
tunnel, a blank stretch) and sit on it while the robot drives on: measured on Nordland, ~10 %
of all frames were matched as "stopped", nearly all of them wrongly (README, issue 7).
"""

from __future__ import annotations

import numpy as np

#: Up to this view change (in map steps) a stationary state pays nothing, from ``FULL`` on it
#: pays the whole ``stop_view_cost``; linear in between. ``FREE`` is the smallest whole step
#: above the 90th percentile of a stopped camera's view change on the development data
#: (1.06 on the demo route, README).
FREE, FULL = 1.0, 1.5


def sad_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two SAD descriptors (``SADMatcher``'s distance)."""
    a = np.asarray(a).reshape(-1)
    b = np.asarray(b).reshape(-1)
    return float(np.abs(a.astype(np.int32) - b.astype(np.int32)).mean())


def map_step(templates: np.ndarray, chunk: int = 8192) -> float:
    """The median SAD distance between neighbouring templates ``k`` and ``k + 1`` of the map
    ``(N, D)`` (uint8); NaN for a map of one template or one whose neighbours are all
    identical (no scale to measure a change against)."""
    t = np.asarray(templates)
    n = t.shape[0]
    if n < 2:
        return float('nan')
    out = np.empty(n - 1)
    for a in range(0, n - 1, chunk):
        b = min(n - 1, a + chunk)
        rows = np.asarray(t[a:b + 1]).astype(np.int16)
        out[a:b] = np.abs(rows[1:] - rows[:-1]).mean(axis=1)
    step = float(np.median(out))
    return step if step > 0 else float('nan')


def stop_cost(cost: float, change: float | None) -> float:
    """The log cost a stationary state pays for a view change ``change`` (map steps)."""
    if cost <= 0 or change is None or not np.isfinite(change):
        return 0.0
    return float(cost * min(1.0, max(0.0, (change - FREE) / (FULL - FREE))))


class ViewChange:
    """Streams the view change of each query frame against the previous one.

    ``templates``: the map's SAD descriptors ``(N, D)``. ``update(desc)`` takes the newest
    frame's SAD descriptor and returns its change in map steps (NaN for the first frame of a
    traverse, or when the map gives no scale)."""

    def __init__(self, templates: np.ndarray) -> None:
        self.step = map_step(templates)
        self.reset()

    def reset(self) -> None:
        self._prev = None

    def update(self, desc: np.ndarray) -> float:
        desc = np.asarray(desc).reshape(-1)
        prev, self._prev = self._prev, desc.copy()
        if prev is None or prev.shape != desc.shape or not np.isfinite(self.step):
            return float('nan')
        return sad_distance(desc, prev) / self.step


def view_changes(templates: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """``ViewChange`` over a whole query traverse ``(T, D)``: ``(T,)`` (the first NaN)."""
    vc = ViewChange(templates)
    return np.array([vc.update(q) for q in np.asarray(queries)])


def for_store(store, config) -> ViewChange | None:
    """The ``ViewChange`` of a map for an engine configuration, or None when the
    configuration does not use it (``stop_view_cost`` 0) or cannot (no sad method)."""
    if config.stop_view_cost <= 0 or 'sad' not in config.methods or \
            'sad' not in store.descriptors:
        return None
    stored = store.stored('sad') if hasattr(store, 'stored') else None
    templates = stored.array() if stored is not None else store.descriptors['sad']
    vc = ViewChange(templates)
    if stored is not None:
        stored.release()
    return vc

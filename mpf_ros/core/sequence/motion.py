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
of all frames were matched as "stopped", nearly all of them wrongly.

Two more uses of the same cue (also beyond the paper):

- **Evidence by view change** (``evidence_weight``): a frame counts as ``min(1, change)``
  frames of evidence, and the filter's memory fades by ``memory ** weight`` instead of
  ``memory``. A camera that sees the same view again (a stop) or sees half a template's worth
  of new view (half speed) adds that much new information and no more, so a long stop no
  longer fills the memory with one view repeated (and forgets where the robot stopped), and
  a blank stretch (a tunnel, a black frame, where the view does not change although the robot
  drives on) is crossed by dead reckoning on the evidence from before it. One step of the map
  is one frame's worth of evidence: no new constant.
- **A still view at a textured place** (``move_cost``): the moving states of a template pay
  up to ``move_view_cost`` (log) per frame while the view changed by less than a quarter of
  what the map changes at that template (the larger SAD distance from the template to its two
  neighbours, ``local_steps``). This is what tells a stop from a tunnel: a tunnel's templates
  look alike, so a still view there is what a moving robot sees; where the map changes by a
  template's worth per template, a robot that moves at the slowest moving class (1/2,
  half a local step per frame) sees about half of that, and one that stood still sees noise.
  The charge starts at half of the slowest class's change (``MOVE_FREE`` = 0.25) and is full
  at 0. Without it, evidence by view change lets a stopped robot's path coast on through the
  stop (a frame without new evidence says nothing against driving on). With
  ``move_view_span`` (robust) a state that steps ``d`` templates into ``k`` is charged
  against what the map changes over that step (``span_steps``: the larger of the local
  step and the change from ``k - d`` to ``k``): where the mapping robot waited at a station,
  the map does not change inside the stretch, and a path that coasts from a textured place
  into it crossed the change at its entrance.
- **A view that changed over two frames** (``ViewChange.change2``, ``stay_view_cost``): a
  stationary state that was stationary the frame before too pays ``stop_cost``'s ramp on the
  view change over those two frames. A stopped camera's view changes by noise over two
  frames as over one, a moving camera's grows, so a half-speed robot (every frame under the
  one-frame ramp) or one crossing a stretch where a generic template matches a little
  better than the route is not held on one template. The same ramp and cost: no new
  constant.
"""

from __future__ import annotations

import numpy as np

#: Up to this view change (in map steps) a stationary state pays nothing, from ``FULL`` on it
#: pays the whole ``stop_view_cost``; linear in between. ``FREE`` is the smallest whole step
#: above the 90th percentile of a stopped camera's view change on the development data
#: (1.06 on the demo route).
FREE, FULL = 1.0, 1.5

#: The moving states of a template pay ``move_view_cost`` in full for a view change of 0 and
#: nothing from ``MOVE_FREE`` times the map's local step there on (linear in between): half
#: the change of the slowest moving speed class (1/2 template per frame).
MOVE_FREE = 0.25


def sad_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two SAD descriptors (``SADMatcher``'s distance)."""
    a = np.asarray(a).reshape(-1)
    b = np.asarray(b).reshape(-1)
    return float(np.abs(a.astype(np.int32) - b.astype(np.int32)).mean())


def adjacent_distances(templates: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """SAD distances between neighbouring templates ``k`` and ``k + 1`` of the map ``(N, D)``
    (uint8): ``(N - 1,)``, read in chunks (a memory-mapped map is not loaded whole)."""
    t = np.asarray(templates)
    n = t.shape[0]
    out = np.empty(max(n - 1, 0))
    for a in range(0, n - 1, chunk):
        b = min(n - 1, a + chunk)
        rows = np.asarray(t[a:b + 1]).astype(np.int16)
        out[a:b] = np.abs(rows[1:] - rows[:-1]).mean(axis=1)
    return out


def _median_step(adjacent: np.ndarray) -> float:
    if adjacent.size == 0:
        return float('nan')
    step = float(np.median(adjacent))
    return step if step > 0 else float('nan')


def map_step(templates: np.ndarray, chunk: int = 8192) -> float:
    """The median SAD distance between neighbouring templates ``k`` and ``k + 1`` of the map
    ``(N, D)`` (uint8); NaN for a map of one template or one whose neighbours are all
    identical (no scale to measure a change against)."""
    return _median_step(adjacent_distances(templates, chunk))


def local_steps(adjacent: np.ndarray, step: float) -> np.ndarray:
    """How much the map changes at each template, in map steps: the larger SAD distance from
    template k to its neighbours k - 1 and k + 1 over the median ``step``, ``(N,)``
    (``adjacent`` from ``adjacent_distances``). NaN everywhere without a scale."""
    a = np.asarray(adjacent, np.float64)
    n = a.size + 1
    if a.size == 0 or not np.isfinite(step):
        return np.full(n, np.nan)
    return np.maximum(np.r_[a[:1], a], np.r_[a, a[-1:]]) / step


def evidence_weight(change: float | None) -> float:
    """How many frames of evidence a frame whose view changed by ``change`` map steps counts
    as: ``min(1, change)``; 1 when the change is unknown (the first frame, no scale)."""
    if change is None or not np.isfinite(change):
        return 1.0
    return float(min(1.0, max(0.0, change)))


def span_distances(templates: np.ndarray, spans: int, chunk: int = 8192) -> np.ndarray:
    """SAD distances between templates ``k - d`` and ``k`` of the map ``(N, D)`` (uint8) for
    ``d = 1 .. spans``: ``(spans, N)``, NaN where ``k < d``; one pass over the map in chunks
    (a memory-mapped map is read once, not once per step size)."""
    t = np.asarray(templates)
    n = t.shape[0]
    out = np.full((max(int(spans), 1), n), np.nan)
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        lo = max(0, a - out.shape[0])
        rows = np.asarray(t[lo:b]).astype(np.int16)
        for d in range(1, out.shape[0] + 1):
            first = max(a, d)  # the first k of this chunk with a template d before it
            if first >= b:
                continue
            late = rows[first - lo:b - lo]
            early = rows[first - d - lo:b - d - lo]
            out[d - 1, first:b] = np.abs(late - early).mean(axis=1)
    return out


def span_steps(far: np.ndarray, step: float, local: np.ndarray) -> np.ndarray:
    """How much the map changes into each template over a step of ``d`` templates, in map
    steps: ``(S, N)``, row ``d - 1`` the larger of ``local`` (``local_steps``) and the
    SAD distance from template ``k - d`` to ``k`` (``far``, ``span_distances``) over the
    median ``step`` (``local`` where ``k < d``). Row 0 is ``local`` itself. A moving state that stepped ``d`` templates to
    ``k`` claims a view change of about that much (``move_view_span``): where the map stood
    still from ``k - 1`` on (the mapping robot waited at a station) ``local`` is ~0 at
    ``k``, but a path that came from before the wait crossed the change into it."""
    local = np.asarray(local, np.float64)
    out = np.empty((far.shape[0], local.shape[0]))
    out[:] = local
    if not np.isfinite(step) or out.shape[0] == 1:
        return out
    np.fmax(out[1:], far[1:] / step, out=out[1:])
    return out


def local_ceiling(local: np.ndarray | None) -> float:
    """The largest finite local step of a map (``local_steps``); 0 when there is none (then
    no template is ever charged)."""
    if local is None:
        return 0.0
    finite = np.asarray(local)[np.isfinite(local)]
    return float(finite.max()) if finite.size else 0.0


def move_cost(cost: float, change: float | None, local: np.ndarray | None,
              idx: np.ndarray | None = None,
              ceiling: float | None = None) -> np.ndarray | None:
    """The log cost of the moving states of each template (``(N,)``, or of the templates
    ``idx``) for a view change ``change`` (map steps) against the map's ``local`` steps
    (``local_steps``; or ``(S, N)`` per step size, ``span_steps``, giving ``(S, N)`` costs:
    row ``d - 1`` for the states that step ``d`` templates); None when nothing is charged. ``ceiling`` (``local_ceiling(local)``)
    lets a frame whose view changed by ``MOVE_FREE`` times it or more, which charges no
    template (the usual case while driving), skip the per-template pass."""
    if cost <= 0 or local is None or change is None or not np.isfinite(change):
        return None
    if ceiling is not None and change >= MOVE_FREE * ceiling:
        return None
    loc = local if idx is None else local[..., idx]
    with np.errstate(divide='ignore', invalid='ignore'):
        ratio = change / loc
    # a template whose neighbours look alike (loc ~ 0) or unknown (NaN) is never charged
    ratio = np.where(np.isfinite(ratio), ratio, np.inf)
    return cost * np.clip(1.0 - ratio / MOVE_FREE, 0.0, 1.0)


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

    def __init__(self, templates: np.ndarray, spans: int = 0) -> None:
        far = span_distances(templates, spans) if spans > 0 else None
        adjacent = adjacent_distances(templates) if far is None else far[0, 1:]
        self.step = _median_step(adjacent)
        #: how much the map changes at each template, in map steps (``local_steps``)
        self.local = local_steps(adjacent, self.step)
        #: with ``spans`` > 0, how much it changes into each template over steps of 1 ..
        #: ``spans`` templates (``span_steps``, ``(spans, N)``), else None
        self.spans = None if far is None else span_steps(far, self.step, self.local)
        #: what the engine's moving states are charged against: ``spans`` when there,
        #: else ``local``
        self.map_steps = self.local if self.spans is None else self.spans
        self.ceiling = local_ceiling(self.map_steps)
        self.reset()

    def reset(self) -> None:
        self._prev = None
        self._prev2 = None
        #: the newest frame's view change over two frames (against the frame before the
        #: previous one; ``stay_view_cost``), NaN while unknown
        self.change2 = float('nan')

    def update(self, desc: np.ndarray) -> float:
        desc = np.asarray(desc).reshape(-1)
        prev, prev2 = self._prev, self._prev2
        self._prev2, self._prev = self._prev, desc.copy()
        self.change2 = self._change(desc, prev2)
        return self._change(desc, prev)

    def _change(self, desc: np.ndarray, other) -> float:
        if other is None or other.shape != desc.shape or not np.isfinite(self.step):
            return float('nan')
        return sad_distance(desc, other) / self.step

    def over(self, queries: np.ndarray) -> np.ndarray:
        """The view changes of a whole query traverse ``(T, D)`` from a fresh start: ``(T,)``
        (the first NaN)."""
        return self.over_both(queries)[0]

    def over_both(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(view changes, view changes over two frames)`` of a whole query traverse, each
        ``(T,)`` (NaN where there is no earlier frame)."""
        self.reset()
        one, two = [], []
        for q in np.asarray(queries):
            one.append(self.update(q))
            two.append(self.change2)
        return np.array(one, dtype=np.float64), np.array(two, dtype=np.float64)


def _from_sad(store, use):
    """``use(templates)`` on a map's SAD descriptors ``(N, D)``, read from the stored file
    where the store is memory-mapped (and released after)."""
    stored = store.stored('sad') if hasattr(store, 'stored') else None
    templates = stored.array() if stored is not None else store.descriptors['sad']
    try:
        return use(templates)
    finally:
        if stored is not None:
            stored.release()


def store_local_steps(store) -> np.ndarray | None:
    """``local_steps`` of a map (a ``TemplateStore``) from its SAD descriptors ``(N,)``, or
    None when it has no sad method."""
    if 'sad' not in store.descriptors:
        return None
    adjacent = _from_sad(store, adjacent_distances)
    return local_steps(adjacent, _median_step(adjacent))


def view_changes(templates: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """``ViewChange`` over a whole query traverse ``(T, D)``: ``(T,)`` (the first NaN)."""
    return ViewChange(templates).over(queries)


def uses_view(config) -> bool:
    """Whether an engine configuration uses the view-change cue at all."""
    return config.motion_model == 'speed' and (
        config.stop_view_cost > 0 or config.move_view_cost > 0 or config.view_evidence
        or config.stay_view_cost > 0)


def for_store(store, config) -> ViewChange | None:
    """The ``ViewChange`` of a map for an engine configuration, or None when the
    configuration does not use it (``uses_view``) or cannot (no sad method)."""
    if not uses_view(config) or 'sad' not in config.methods or \
            'sad' not in store.descriptors:
        return None
    spans = span_count(config)
    return _from_sad(store, lambda t: ViewChange(t, spans))


def span_count(config) -> int:
    """How many step sizes ``ViewChange`` measures the map over for a configuration
    (``span_steps``): ``v_max`` with ``move_view_span`` and a still-view charge, else 0."""
    return int(config.v_max) if config.move_view_span and config.move_view_cost > 0 else 0

"""The HMM pieces: observation normalisation, quality ratio and the O(N) Viterbi.

Shapes: a distance vector ``D`` is ``(N,)`` over the N templates, smaller = more similar. An
emission column ``E`` is ``(N,)`` of summed log observations, larger (closer to 0) = more likely.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

from mpf_ros.core.sequence.offroute import OffRoute, entry_table, walk_costs, walked_off


def normalise_observation(d: np.ndarray, eps: float = 0.001, o_thresh: float = 0.5) -> np.ndarray:
    """Paper eq. 2: ``O = (max D - D) / (max D - min D) - eps``, floored to ``eps`` below
    ``o_thresh``. Returns ``(N,)`` float64 in ``[eps, 1 - eps]``, ``1 - eps`` = best template.

    A flat ``D`` (max == min, or any non-finite value) carries no information: every template
    gets ``1 - eps``, which adds the same constant to every emission (never NaN).
    """
    d = np.asarray(d, dtype=np.float64)
    lo, hi = float(d.min()), float(d.max())
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
        return np.full(d.shape, 1.0 - eps)
    o = (hi - d) / (hi - lo) - eps
    o[o < o_thresh] = eps
    return o


def local_contrast(d: np.ndarray, window: int) -> np.ndarray:
    """SeqSLAM's local contrast enhancement of a distance vector: ``(D(k) - mean) / std`` over
    the templates ``k - window/2 .. k + window/2`` (cumulative sums, O(N)). A flat
    neighbourhood gives 0."""
    d = np.asarray(d, dtype=np.float64)
    n = d.shape[0]
    half = window // 2
    c1 = np.concatenate(([0.0], np.cumsum(d)))
    c2 = np.concatenate(([0.0], np.cumsum(d * d)))
    k = np.arange(n)
    lo = np.maximum(k - half, 0)
    hi = np.minimum(k + half + 1, n)
    cnt = hi - lo
    mean = (c1[hi] - c1[lo]) / cnt
    std = np.sqrt(np.maximum((c2[hi] - c2[lo]) / cnt - mean * mean, 0.0))
    return np.where(std > 1e-12, (d - mean) / np.where(std > 1e-12, std, 1.0), 0.0)


def normalise_robust(d: np.ndarray, eps: float = 0.001, o_thresh: float = 0.5,
                     quantile: float = 0.5) -> np.ndarray:
    """Like eq. 2 but scaled between min(D) and the ``quantile`` of D instead of max(D), so a
    few outlying templates (near-blank frames) cannot squash every other one towards the best
    value. Templates beyond the quantile get ``eps``."""
    d = np.asarray(d, dtype=np.float64)
    if not np.all(np.isfinite(d)):
        return np.full(d.shape, 1.0 - eps)
    lo = float(d.min())
    hi = float(np.partition(d, int(quantile * (d.shape[0] - 1)))[int(quantile * (d.shape[0] - 1))])
    if hi <= lo:
        return np.full(d.shape, 1.0 - eps)
    o = np.minimum((hi - d) / (hi - lo), 1.0) - eps
    o[o < o_thresh] = eps
    return o


def column_quality(e: np.ndarray, r_window: int) -> float:
    """Quality of one column (paper section III-D): ``max(E) / max(E outside +-R of argmax)``.

    Values are logs (<= 0), so a SMALL ratio means a distinctive best match. Returns 1.0 when
    nothing lies outside the window.
    """
    return ratio_at(e, int(np.argmax(e)), r_window)


def max_outside(e: np.ndarray, k: int, r_window: int) -> float:
    """``max(e)`` over the indices outside ``[k - R, k + R]``; ``-inf`` if there are none."""
    n = e.shape[0]
    lo, hi = max(0, k - r_window), min(n, k + r_window + 1)
    outside = -np.inf
    if lo > 0:
        outside = float(e[:lo].max())
    if hi < n:
        outside = max(outside, float(e[hi:].max()))
    return outside


def max_outside_among(values: np.ndarray, idx: np.ndarray, k: int, r_window: int) -> float:
    """``max_outside`` of a column held over the templates ``idx`` only (``values[i]`` at
    template ``idx[i]``): the largest value at a template outside ``[k - R, k + R]``;
    ``-inf`` if there is none."""
    out = (idx < k - r_window) | (idx > k + r_window)
    return float(values[out].max()) if out.any() else -np.inf


def ratio_at(e: np.ndarray, k: int, r_window: int) -> float:
    """``e[k] / max(e outside [k - R, k + R])``; 1.0 if that outside set is empty."""
    outside = max_outside(e, k, r_window)
    if not np.isfinite(outside) or outside == 0.0:
        return 1.0
    return float(e[k] / outside)


def step_costs(config) -> np.ndarray | None:
    """The window model's log cost of each in-window step ``d = 0 .. v_max`` (beyond the
    paper): ``-step_penalty * |d - reference_speed|``; None without a step penalty."""
    if config.step_penalty == 0:
        return None
    return -config.step_penalty * np.abs(np.arange(config.v_max + 1) - config.reference_speed)


def viterbi_step(prev: np.ndarray, v_max: int, log_eps: float,
                 out: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """One max-plus step with the banded transition of eq. 3, in O(N * v_max).

    ``best[k] = max(max_{j in [k - v_max, k]} prev[j], max_j prev[j] + log_eps)`` and the
    argmax ``j`` (the smallest index among ties, exactly as the dense form's ``argmax``).
    ``out`` may give preallocated ``(best float64 (N,), arg int64 (N,))`` arrays.
    """
    n = prev.shape[0]
    w = min(v_max, n - 1)
    if out is None:
        best, arg = np.empty(n), np.empty(n, dtype=np.int64)
    else:
        best, arg = out
    best[:] = prev
    for d in range(1, w + 1):
        np.maximum(best[d:], prev[:-d], out=best[d:])
    idx = _arange(n)
    arg[:] = idx
    eq = np.empty(n, dtype=bool)
    for d in range(1, w + 1):  # a larger d (smaller j) overrides: first maximum, as argmax
        np.equal(prev[:-d], best[d:], out=eq[d:])
        np.copyto(arg[d:], idx[:-d], where=eq[d:])
    g = int(np.argmax(prev))
    jump = prev[g] + log_eps
    reach = jump >= best
    if reach.any():
        take = jump > best
        np.copyto(arg, g, where=take | (reach & (g < arg)))
        np.copyto(best, jump, where=take)
    return best, arg


_ARANGE = np.arange(0)


def _arange(n: int) -> np.ndarray:
    global _ARANGE
    if _ARANGE.shape[0] < n:
        _ARANGE = np.arange(n)
    return _ARANGE[:n]


def viterbi_step_dense(prev: np.ndarray, v_max: int, log_eps: float) -> tuple[np.ndarray, np.ndarray]:
    """The same step with the dense ``(N, N)`` transition matrix (the authors' form; tests)."""
    n = prev.shape[0]
    j = np.arange(n)[:, None]
    k = np.arange(n)[None, :]
    t = np.where((k - j >= 0) & (k - j <= v_max), 0.0, log_eps)
    m = prev[:, None] + t
    return m.max(axis=0), m.argmax(axis=0)


def viterbi(emissions: np.ndarray, v_max: int, eps: float, dense: bool = False,
            step_cost: np.ndarray | None = None,
            segments=None) -> tuple[np.ndarray, np.ndarray]:
    """Viterbi without a prior over ``emissions`` ``(tau, N)`` (oldest first).

    Returns ``(path, scores)``: ``path`` ``(tau,)`` template indices (``path[-1]`` is the match
    of the newest frame), ``scores`` ``(tau, N)`` accumulated log scores.

    The forward pass keeps only the scores (the banded max of ``viterbi_step``); backtracking
    recomputes the argmax at the one state the path visits per step, which is O(v_max)
    instead of storing an ``(tau, N)`` argmax table. The result, ties included, is that of
    the dense ``(N, N)`` form (``dense=True``).

    ``step_cost`` (beyond the paper, ``(v_max + 1,)``, <= 0) adds a log cost to each in-window
    step ``d = k - j`` (the paper's window is all zeros); only the fast form supports it.
    ``segments`` (``core/map/segments.py``; only the fast form): no in-window step from one
    segment into the next (a path gets there by the jump only).
    """
    if (step_cost is not None or segments is not None) and dense:
        raise ValueError('step_cost and segments are only supported by the O(N) form')
    if segments is not None and segments.single:
        segments = None
    tau, n = emissions.shape
    log_eps = float(np.log(eps))
    scores = np.empty((tau, n))
    scores[0] = emissions[0]
    w = min(v_max, n - 1)
    if dense:
        back = np.empty((max(tau - 1, 0), n), dtype=np.int64)
        for i in range(1, tau):
            best, back[i - 1] = viterbi_step_dense(scores[i - 1], v_max, log_eps)
            scores[i] = best + emissions[i]
    else:
        gbest = np.empty(max(tau - 1, 0), dtype=np.int64)
        for i in range(1, tau):
            prev, cur = scores[i - 1], scores[i]
            if step_cost is None:
                cur[:] = prev
                for d in range(1, w + 1):
                    np.maximum(cur[d:], prev[:-d], out=cur[d:])
            else:
                cur[:] = prev + step_cost[0]
                for d in range(1, w + 1):
                    np.maximum(cur[d:], prev[:-d] + step_cost[d], out=cur[d:])
            if segments is not None:  # the templates a step could enter from the segment before
                dest, off = segments.crossings(w)
                val = prev[dest] + (0.0 if step_cost is None else step_cost[0])
                for d in range(1, w + 1):
                    c = 0.0 if step_cost is None else step_cost[d]
                    np.maximum(val, np.where(off >= d, prev[np.maximum(dest - d, 0)] + c,
                                             -np.inf), out=val)
                cur[dest] = val
            g = int(np.argmax(prev))
            gbest[i - 1] = g
            np.maximum(cur, prev[g] + log_eps, out=cur)
            cur += emissions[i]
    path = np.empty(tau, dtype=np.int64)
    path[-1] = int(np.argmax(scores[-1]))
    for i in range(tau - 1, 0, -1):
        k = int(path[i])
        if dense:
            path[i - 1] = back[i - 1, k]
            continue
        prev = scores[i - 1]
        lo = max(0, k - w) if segments is None else max(int(segments.first[k]), k - w)
        window = prev[lo:k + 1]
        if step_cost is not None:
            window = window + step_cost[k - np.arange(lo, k + 1)]
        jw = int(np.argmax(window))
        j = lo + jw
        g = int(gbest[i - 1])
        jump = prev[g] + log_eps
        path[i - 1] = g if jump > window[jw] or (jump == window[jw] and g < j) else j
    return path, scores


def add_frame(model, cur: np.ndarray, emission: np.ndarray, weight: float, stop_cost: float,
              move_cost: np.ndarray | None) -> None:
    """The part of a velocity-state filter step after the transitions, in place on the
    ``(states, K)`` scores ``cur``: fade the memory by ``model.memory ** weight``, add
    ``weight`` times the emission ``(K,)``, charge ``model.stationary`` states ``stop_cost``
    and ``model.moving`` states ``move_cost`` ``(K,)``, or ``(S, K)`` per step size: row
    ``min(d, S) - 1`` for a state that steps ``d`` templates (``SpeedFilter.step``)."""
    if weight == 1.0:
        cur *= model.memory
        cur += emission[None, :]
    else:
        cur *= model.memory ** weight
        cur += weight * emission[None, :]
    if stop_cost > 0:
        cur[model.stationary] -= stop_cost
    if move_cost is None:
        return
    if move_cost.ndim == 1:
        cur[model.moving] -= move_cost[None, :]
        return
    last = move_cost.shape[0]
    for i, step in model.moving_steps:
        cur[i] -= move_cost[min(step, last) - 1]


def shifted_max(row: np.ndarray, src: np.ndarray, step: int, jitter: tuple[int, ...],
                cost: float, tmp: np.ndarray) -> None:
    """``row[k] = max(src[k - step], max(src[k - d] for d in jitter) + cost)`` over the
    templates (``-inf`` where no source lies inside the map): a speed state's best entry at
    its own step and, at ``cost``, one template off it (``SpeedFilter.step``), ``jitter`` a
    subset of ``(step - 1, step + 1)``. The jitter steps are maximised before their common
    cost is added (the same values: adding a constant keeps the order), into ``tmp``
    (``(N,)``, scratch) indexed by the source of the on-step entry, so each state costs
    three passes over the map instead of six (this runs for every state at every frame)."""
    n = row.shape[0]
    lo, hi = step - 1 in jitter, step + 1 in jitter
    if n <= step + 1:  # a map shorter than the steps: the plain definition
        row.fill(-np.inf)
        for d, c in ((step, 0.0), *((d, cost) for d in jitter)):
            if 0 <= d < n:
                np.maximum(row[d:], src[:n - d] + c, out=row[d:])
        return
    row[:step] = -np.inf
    if not (lo or hi):
        row[step:] = src[:n - step]
        return
    # tmp[j]: the best jitter source of the entry whose on-step source is j (j + 1 one
    # template short of the step, j - 1 one beyond it), its cost added
    if lo and hi:
        np.maximum(src[2:], src[:-2], out=tmp[1:n - 1])
        tmp[0], tmp[n - 1] = src[1], src[n - 2]
        tmp += cost
    elif lo:
        np.add(src[1:], cost, out=tmp[:n - 1])
    else:
        np.add(src[:-1], cost, out=tmp[1:])
        tmp[0] = -np.inf
    np.maximum(src[:n - step], tmp[:n - step], out=row[step:])
    if lo and step >= 1:  # one template short of the step reaches row step - 1 from src[0]
        row[step - 1] = src[0] + cost


class SpeedFilter:
    """Velocity-state HMM over ``(template, speed state)`` with a fading memory (beyond the
    paper), streaming in O(N * states) per frame.

    Speed classes ``v`` (templates per frame) are rationals ``p / q`` with a small ``q``
    (0, 1/3, 1/2, 2/3, 1, 4/3, 3/2, 2, 3, 7/2, 4, 5 by default). A class of ``q`` phases
    moves along a straight line: phase ``f`` steps ``floor((f + 1) v) - floor(f v)``
    templates, so 1/2 alternates 0 and 1, 3/2 alternates 1 and 2 and 7/2 3 and 4, at no
    cost; a step one template off that costs ``jitter_cost``; going to any other class (any
    phase) costs ``change_cost``, except that a class faster than ``free_max``, or slower
    than ``free_min`` but moving, or not one of ``free_speeds`` (when given: the thirds and
    5/2 between the coarser classes), is entered only from its neighbouring classes (and a
    class that is not restricted so also from a restricted neighbour: 3x from 7/2, half
    speed from a crawl, 1x from 2/3). So a path pays for *changes* of speed and for jitter,
    never for the speed itself: a robot that drives at 0.5x, 1x, 2x, 3x, 4x or 5x the
    mapping speed, or stands still, is followed by a straight path of its own class. The
    paper's jump from the best state to anywhere is kept for relocalisation, as a proper
    probability: ``eps`` in all, ``eps / N`` to each template (the paper's ``log eps`` to
    each of N templates would give a kidnapping more mass than driving on as soon as N > 1 /
    eps, and puts a floor of ``N * eps`` under every rival in the posterior).

    Instead of re-running max-plus Viterbi over the last ``S_max`` frames at every frame (the
    paper's sequence, O(S_max * N * states) per frame), the filter keeps one score per state
    and discounts the past by ``memory`` per frame: ``S_t = E_t + memory * max(S_{t-1} +
    transition)``. ``memory = 1 - 1 / S_max`` gives the same effective sequence length as the
    paper's ``S_max`` (the weights of the past frames sum to ``S_max``). The best path over
    the last ``history`` frames is recovered by backtracking over stored scores.
    """

    def __init__(self, n: int, speeds: tuple[float, ...], v_max: int, change_cost: float,
                 jitter_cost: float, memory: float, eps: float, history: int,
                 free_max: float = math.inf, free_min: float = 0.0,
                 free_speeds: tuple[float, ...] | None = None, segments=None,
                 off_level: float | None = None) -> None:
        self.n = int(n)
        #: the map's segments (``core/map/segments.py``): no step crosses into the next one
        self.segments = None if segments is None or segments.single else segments
        self.change_cost = float(change_cost)
        self.jitter_cost = float(jitter_cost)
        self.memory = float(memory)
        self.log_eps = float(np.log(eps / max(self.n, 1)))
        self.history = int(history)
        #: the off-route state (``offroute.OffRoute``; None: the robot is always on the map)
        self.off = None if off_level is None else OffRoute(
            off_level, float(np.log(eps)), -float(np.log(max(self.n, 1))), self.memory,
            self.history)
        states = []  # (class index, on-speed step, previous-phase state index)
        self.speeds = tuple(float(v) for v in speeds if v <= v_max)
        if not self.speeds:
            raise ValueError(f'no speed class <= v_max {v_max}')
        self.state_speed = []
        for c, v in enumerate(self.speeds):
            fr = Fraction(v).limit_denominator(6)
            q = fr.denominator
            first = len(states)
            for f in range(q):
                step = math.floor(fr * (f + 1)) - math.floor(fr * f)
                prev = first + (f - 1) % q
                states.append((c, step, prev))
                self.state_speed.append(float(fr))
        self.states = states
        self.stationary = np.array([v == 0.0 for v in self.state_speed], bool)
        # the states that step forward at this frame (a 1/2 class's 0-step phase does not)
        self.moving = np.array([step > 0 for _, step, _ in states], bool)
        # ... and their steps, for a still-view charge per step size (``add_frame``)
        self.moving_steps = [(i, step) for i, (_, step, _) in enumerate(states) if step > 0]
        # steps a state may be entered with: (d, log cost)
        self.entries = [[(d, -self.jitter_cost * abs(d - step))
                         for d in (step - 1, step, step + 1) if 0 <= d <= v_max]
                        for _, step, _ in states]
        # the jitter steps of each state (one template off its own step), for ``step``
        self._jitter_steps = [tuple(d for d, _ in e if d != step)
                              for e, (_, step, _) in zip(self.entries, states)]
        # which classes a class may be entered from at change_cost: any class up to free_max
        # from any of them (a robot starts, stops and changes speed at once); a faster class
        # only from its neighbours (a robot reaches 5x through 4x), so a path cannot leap
        # far ahead of the robot in one frame through the fast classes
        # (and a class slower than free_min, other than standing still, likewise: a robot
        # slows to a crawl through half speed or starts from a stop, so a path that falls
        # behind the robot does not take up a crawl at once)
        n_cls = len(self.speeds)
        # (and a class that free_speeds does not name, a speed between two of the coarser
        # classes such as 2/3, 4/3 or 5/2, reached through one of them)
        free = {c for c, v in enumerate(self.speeds)
                if v <= free_max + 1e-9 and (v == 0.0 or v >= free_min - 1e-9)
                and (free_speeds is None or any(abs(v - u) < 1e-6 for u in free_speeds))}
        sources = []
        for c in range(n_cls):
            near = {x for x in (c - 1, c, c + 1) if 0 <= x < n_cls}
            if c in free:  # any free class, and a restricted neighbour
                src = free | {x for x in near if x not in free}
            else:
                src = near
            sources.append(frozenset(src))
        cls_of = np.array([c for c, _, _ in states])
        # a class's states are consecutive rows: (first, end) of each (per-class maxima)
        self._class_rows = [(int(r[0]), int(r[-1]) + 1)
                            for r in (np.flatnonzero(cls_of == c) for c in range(n_cls))]
        groups = sorted(set(sources), key=sorted)  # the distinct source sets
        self._groups = [sorted(g) for g in groups]
        self._state_group = [groups.index(sources[c]) for c in cls_of]
        # the free classes' maximum is shared by every group that holds them all: each such
        # group is that one maximum and its few other classes (``entered``)
        self._free = sorted(free)
        self._group_rest = [sorted(set(g) - free) if free <= set(g) else None
                            for g in self._groups]
        # the restricted classes some group adds to the free classes' maximum
        self._rest_classes = sorted({c for r in self._group_rest if r for c in r})
        # per state, the states it may be entered from by a change (backtracking)
        self.source_states = np.array([[cls_of[j] in sources[cls_of[s]]
                                        for j in range(len(states))]
                                       for s in range(len(states))], bool)
        # the first frame's log cost per state: a restricted class is entered only through a
        # change from a neighbour, so a path in it has paid at least one change, also when it
        # is already there at the start (otherwise a crawl or a 5x path would be free at
        # the start of a traverse and nowhere else)
        self.start_cost = np.array([0.0 if cls_of[s] in free else self.change_cost
                                    for s in range(len(states))])
        # the templates from which a step of d walks past the end of their segment (into
        # the off-route state), per step d
        last = np.full(self.n, self.n - 1) if self.segments is None else self.segments.last
        self._walk = walk_costs(entry_table(self.entries), last - np.arange(self.n))
        self.reset()

    def entered(self, prev: np.ndarray, out: np.ndarray | None = None,
                stay_cost: float = 0.0) -> np.ndarray:
        """``(states, M)``: the best score each state can be entered with from ``prev``
        ``(states, M)`` before its step: its own previous phase at no cost (a stationary state
        that stays stationary at ``stay_cost``), or a change of class (from the classes it may
        be entered from) at ``change_cost``."""
        if out is None:
            out = np.empty_like(prev)
        mu = self.change_cost
        if len(self._groups) == 1:  # every class from every class: the best of all states
            best = prev.max(axis=0)
            best -= mu
            grp = [best]
        else:  # row by row: a reduction over a fancy-indexed stack costs 10x more here
            # (the change cost is taken off each maximum once, before the groups share it:
            # the same values, max(a, b) - mu == max(a - mu, b - mu) in floating point)
            cls_max = self._class_max(prev)
            bufs = self._buffers('group', len(self._groups) + 1, prev)
            free = None
            if len(self._free) > 1 and any(r is not None for r in self._group_rest):
                free = bufs[-1]
                np.maximum(cls_max[self._free[0]], cls_max[self._free[1]], out=free)
                for c in self._free[2:]:
                    np.maximum(free, cls_max[c], out=free)
                free -= mu
                rest_less = {}  # a restricted neighbour's maximum less mu, once a frame
                spare = iter(self._buffers('rest', len(self._rest_classes), prev))
                for c in self._rest_classes:
                    rest_less[c] = np.subtract(cls_max[c], mu, out=next(spare))
            grp = []
            for buf, g, rest in zip(bufs, self._groups, self._group_rest):
                if free is not None and rest is not None:
                    if not rest:
                        grp.append(free)
                        continue
                    np.maximum(free, rest_less[rest[0]], out=buf)
                    for c in rest[1:]:
                        np.maximum(buf, rest_less[c], out=buf)
                elif len(g) == 1:
                    np.subtract(cls_max[g[0]], mu, out=buf)
                else:
                    np.maximum(cls_max[g[0]], cls_max[g[1]], out=buf)
                    for c in g[2:]:
                        np.maximum(buf, cls_max[c], out=buf)
                    buf -= mu
                grp.append(buf)
        for i, (_, _, p) in enumerate(self.states):
            own = prev[p] - stay_cost if stay_cost > 0 and self.stationary[i] else prev[p]
            np.maximum(own, grp[self._state_group[i]], out=out[i])
        return out

    def _class_max(self, prev: np.ndarray) -> list[np.ndarray]:
        """Each class's best score over its phases ``[(N,)]``: a one-phase class's own row
        (a view, read only), the others pairwise maxima into buffers of their own (a
        reduction over the axis of a few rows costs several times more). ``prev`` may be
        narrower than the map (the fast path's sparse filter passes its active columns)."""
        out = []
        for c, (a, b) in enumerate(self._class_rows):
            if b - a == 1:
                out.append(prev[a])
                continue
            buf = self._class_buf.get(c)
            if buf is None or buf.shape != prev.shape[1:]:  # first use, or sparse columns
                buf = self._class_buf[c] = np.empty(prev.shape[1:], prev.dtype)
            m = np.maximum(prev[a], prev[a + 1], out=buf)
            for r in range(a + 2, b):
                np.maximum(m, prev[r], out=m)
            out.append(m)
        return out

    def _buffers(self, name: str, count: int, prev: np.ndarray) -> list[np.ndarray]:
        """``count`` scratch rows shaped like one row of ``prev``, kept between frames (new
        ones when the width changes: the fast path's sparse columns)."""
        bufs = self._scratch.get(name)
        if bufs is None or len(bufs) != count or (count and (
                bufs[0].shape != prev.shape[1:] or bufs[0].dtype != prev.dtype)):
            bufs = self._scratch[name] = [np.empty(prev.shape[1:], prev.dtype)
                                          for _ in range(count)]
        return bufs

    @property
    def n_states(self) -> int:
        return len(self.states)

    def reset(self) -> None:
        self.t = -1
        h, s = self.history, len(self.states)
        self.scores = np.empty((h, s, self.n))
        self._jump = np.zeros((h, 2), dtype=np.int64)  # argmax (state, template) per frame
        self._stay = np.zeros(h)  # the stay cost of each frame's step (backtracking)
        self._kept = np.empty((s, self.n))
        self._tmp = np.empty(self.n)
        self._class_buf: dict = {}  # a multi-phase class's maximum (``_class_max``)
        self._scratch: dict = {}  # ``entered``'s group maxima (``_buffers``)
        if self.off is not None:
            self.off.reset()

    def step(self, emission: np.ndarray, stop_cost: float = 0.0, weight: float = 1.0,
             move_cost: np.ndarray | None = None, stay_cost: float = 0.0) -> np.ndarray:
        """Add one emission column ``(N,)``; returns the newest scores ``(states, N)``.
        ``stop_cost`` >= 0 is a log cost for the stationary states (speed 0) at this frame
        (``motion.stop_cost``: the view changed, so the camera did not stand still);
        ``weight`` in [0, 1] how many frames of evidence this frame counts as (the emission
        is scaled by it and the memory fades by ``memory ** weight``,
        ``motion.evidence_weight``); ``move_cost`` ``(N,)`` a log cost for the states that
        step forward at this frame, per template (``motion.move_cost``: a still view where the
        map changes), or ``(S, N)``, per step size (``add_frame``); ``stay_cost`` >= 0 a log
        cost for a stationary state that was stationary the frame before too
        (``motion.stop_cost`` of the view change over two frames: a path that stood still
        over both cannot have seen the view change by a map step)."""
        self.t += 1
        h = self.history
        self._stay[self.t % h] = stay_cost
        cur = self.scores[self.t % h]
        if self.t == 0:
            np.subtract(emission[None, :], self.start_cost[:, None], out=cur)
            self._note_best(cur)
            if self.off is not None:
                self.off.step(-np.inf, weight=weight)
            return cur
        prev = self.scores[(self.t - 1) % h]
        kept = self.entered(prev, out=self._kept, stay_cost=stay_cost)
        for i, (_, step, _) in enumerate(self.states):
            shifted_max(cur[i], kept[i], step, self._jitter_steps[i], -self.jitter_cost,
                        self._tmp)
        if self.segments is not None:
            self._segment_entries(cur, kept)
        js, jk = self._jump[(self.t - 1) % h]
        best = float(prev[js, jk])
        # the jump to anywhere from the map's best state, and the return from off the route
        source = best + self.log_eps
        walked = -np.inf
        if self.off is not None:
            source = max(source, self.off.score + self.off.log_return)
            walked = walked_off(kept, *self._walk)
        np.maximum(cur, source, out=cur)
        add_frame(self, cur, emission, weight, stop_cost, move_cost)
        self._note_best(cur)
        if self.off is not None:
            self.off.step(best, walked, weight)
        return cur

    def _segment_entries(self, cur: np.ndarray, kept: np.ndarray) -> None:
        """Enter the first templates of every segment after the first from their own segment
        only: ``shifted_max`` stepped into them from the end of the segment before, as if the
        two were neighbouring places (a few templates per boundary: cheap)."""
        reach = max(d for e in self.entries for d, _ in e)
        dest, off = self.segments.crossings(reach)
        if dest.size == 0:
            return
        for i, (_, step, _) in enumerate(self.states):
            val = np.where(off >= step, kept[i][np.maximum(dest - step, 0)], -np.inf)
            for d in self._jitter_steps[i]:
                np.maximum(val, np.where(off >= d, kept[i][np.maximum(dest - d, 0)]
                                         - self.jitter_cost, -np.inf), out=val)
            cur[i, dest] = val

    def _note_best(self, cur: np.ndarray) -> None:
        s, k = divmod(int(np.argmax(cur)), self.n)
        self._jump[self.t % self.history] = (s, k)

    def final(self) -> np.ndarray:
        """Best score of each template over the speed states at the newest frame ``(N,)``."""
        return self.scores[self.t % self.history].max(axis=0)

    def backtrack(self, match: int, length: int) -> tuple[np.ndarray, np.ndarray]:
        """``(path, speed)`` over the last ``length`` frames (oldest first) ending at template
        ``match``: template and speed (templates per frame) of each frame's state."""
        h = self.history
        length = max(1, min(length, self.t + 1, h))
        path = np.empty(length, dtype=np.int64)
        state = np.empty(length, dtype=np.int64)
        cur = self.scores[self.t % h]
        path[-1], state[-1] = match, int(np.argmax(cur[:, match]))
        mu = self.change_cost
        for back in range(1, length):
            i = length - back
            prev = self.scores[(self.t - back) % h]
            k, s = int(path[i]), int(state[i])
            best_v, best = -np.inf, (k, s)
            p = self.states[s][2]
            stay = self._stay[(self.t - back + 1) % h] if self.stationary[s] else 0.0
            first = 0 if self.segments is None else int(self.segments.first[k])
            for d, cost in self.entries[s]:
                j = k - d
                if j < first:
                    continue
                col = np.where(self.source_states[s], prev[:, j], -np.inf)
                c2 = int(np.argmax(col))
                own = prev[p, j] - stay
                v, src = (own, p) if own >= col[c2] - mu else (col[c2] - mu, c2)
                if v + cost > best_v:
                    best_v, best = v + cost, (j, src)
            js, jk = self._jump[(self.t - back) % h]
            jump = prev[js, jk] + self.log_eps
            back_v = -np.inf if self.off is None else \
                self.off.previous(back) + self.off.log_return
            if max(jump, back_v) > best_v:
                # the jump; from off the route, the path holds its template back to it
                best = (int(jk), int(js)) if jump >= back_v else (k, s)
            path[i - 1], state[i - 1] = best
        self.last_states = state  # the speed states of the path (tests, debugging)
        return path, np.array([self.state_speed[s] for s in state])

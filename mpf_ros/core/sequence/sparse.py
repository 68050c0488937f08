"""The velocity-state filter, the window model's Viterbi and the confidence over the active
templates of each frame only: what ``core/sequence/fast.py`` runs in place of the exact
path's sequence models (its module doc says why that gives the exact path's figures).
"""

from __future__ import annotations

import numpy as np

from mpf_ros.core.config import EngineConfig
from mpf_ros.core.decide.confidence import discounted, hindsight_evidence, new_hindsight
from mpf_ros.core.sequence.engine import NOT_LOCALIZED, MatchResult, MPFEngine, localized_result
from mpf_ros.core.sequence.offroute import OffRoute, entry_table, walk_costs, walked_off
from mpf_ros.core.sequence.hmm import SpeedFilter, add_frame, step_costs

class SparseFilter:
    """``hmm.SpeedFilter`` over the active templates of each frame only (see module doc)."""

    def __init__(self, n: int, config: EngineConfig, segments=None) -> None:
        #: the map's segments (``core/map/segments.py``): no step crosses into the next one
        self.segments = None if segments is None or segments.single else segments
        proto = SpeedFilter(1, tuple(v * config.reference_speed for v in config.speed_classes),
                            config.v_max, config.speed_change_cost, config.speed_jitter_cost,
                            1.0 - 1.0 / config.s_max, config.eps, config.s_max,
                            config.speed_free_max * config.reference_speed,
                            config.speed_free_min * config.reference_speed,
                            config.free_speeds())
        self._proto = proto
        self.states, self.entries = proto.states, proto.entries
        self.state_speed = proto.state_speed
        self.stationary = proto.stationary
        self.moving = proto.moving
        self.moving_steps = proto.moving_steps
        self.mu = proto.change_cost
        self.memory = proto.memory
        self.log_eps = float(np.log(config.eps / max(n, 1)))
        self.history = config.s_max
        #: the off-route state (``offroute.OffRoute``), as the exact filter's
        self.off = None if config.off_route_level is None else OffRoute(
            config.off_route_level, float(np.log(config.eps)), -float(np.log(max(n, 1))),
            self.memory, self.history)
        self._last = np.full(n, n - 1) if self.segments is None else self.segments.last
        self._table = entry_table(self.entries)
        self.reset()

    def reset(self) -> None:
        self.t = -1
        if self.off is not None:
            self.off.reset()
        self._idx: list = [None] * self.history
        self._scores: list = [None] * self.history
        self._jump = np.zeros((self.history, 2), np.int64)  # (state, template) of the best
        self._stay = np.zeros(self.history)  # each frame's stay cost (backtracking)

    def step(self, idx: np.ndarray, emission: np.ndarray, stop_cost: float = 0.0,
             weight: float = 1.0, move_cost: np.ndarray | None = None,
             stay_cost: float = 0.0) -> np.ndarray:
        self.t += 1
        h = self.history
        s = len(self.states)
        self._stay[self.t % h] = stay_cost
        if self.t == 0:
            cur = emission[None, :] - self._proto.start_cost[:, None]
            if self.off is not None:
                self.off.step(-np.inf, weight=weight)
        else:
            pidx, prev = self._idx[(self.t - 1) % h], self._scores[(self.t - 1) % h]
            kept = self._proto.entered(prev, stay_cost=stay_cost)
            cur = np.full((s, idx.shape[0]), -np.inf)
            lookup = {}
            for d in {d for e in self.entries for d, _ in e}:
                pos = np.searchsorted(pidx, idx - d)
                pos_c = np.minimum(pos, pidx.shape[0] - 1)
                ok = pidx[pos_c] == idx - d
                if self.segments is not None and d > 0:  # not from the segment before
                    ok &= idx - d >= self.segments.first[idx]
                lookup[d] = (pos_c, ok)
            for i, entries in enumerate(self.entries):
                row = cur[i]
                for d, cost in entries:
                    pos_c, ok = lookup[d]
                    np.maximum(row, np.where(ok, kept[i, pos_c], -np.inf) + cost, out=row)
            js, jk = self._jump[(self.t - 1) % h]
            jpos = int(np.searchsorted(pidx, jk))
            best = float(prev[js, jpos])
            source, walked = best + self.log_eps, -np.inf
            if self.off is not None:  # the return from off the route, and the walk into it
                source = max(source, self.off.score + self.off.log_return)
                walked = walked_off(kept, *walk_costs(self._table, self._last[pidx] - pidx))
            np.maximum(cur, source, out=cur)
            add_frame(self, cur, emission, weight, stop_cost, move_cost)
            if self.off is not None:
                self.off.step(best, walked, weight)
        self._idx[self.t % h], self._scores[self.t % h] = idx, cur
        st, pos = divmod(int(np.argmax(cur)), idx.shape[0])
        self._jump[self.t % h] = (st, int(idx[pos]))
        return cur

    def backtrack(self, match_pos: int, length: int):
        h = self.history
        length = max(1, min(length, self.t + 1, h))
        path = np.empty(length, np.int64)
        state = np.empty(length, np.int64)
        idx, cur = self._idx[self.t % h], self._scores[self.t % h]
        path[-1], state[-1] = int(idx[match_pos]), int(np.argmax(cur[:, match_pos]))
        mu = self.mu
        for back in range(1, length):
            i = length - back
            pidx, prev = self._idx[(self.t - back) % h], self._scores[(self.t - back) % h]
            k, s = int(path[i]), int(state[i])
            best_v, best = -np.inf, None
            p = self.states[s][2]
            stay = self._stay[(self.t - back + 1) % h] if self.stationary[s] else 0.0
            first = 0 if self.segments is None else int(self.segments.first[k])
            for d, cost in self.entries[s]:
                j = k - d
                if j < first:
                    continue
                jp = int(np.searchsorted(pidx, j))
                if jp >= pidx.shape[0] or pidx[jp] != j:
                    continue
                col = np.where(self._proto.source_states[s], prev[:, jp], -np.inf)
                c2 = int(np.argmax(col))
                own = prev[p, jp] - stay
                v, src = (own, p) if own >= col[c2] - mu else (col[c2] - mu, c2)
                if v + cost > best_v:
                    best_v, best = v + cost, (j, src)
            js, jk = self._jump[(self.t - back) % h]
            jpos = int(np.searchsorted(pidx, jk))
            jump = prev[js, jpos] + self.log_eps
            back_v = -np.inf if self.off is None else \
                self.off.previous(back) + self.off.log_return
            if best is None or max(jump, back_v) > best_v:
                # the jump; from off the route, the path holds its template back to it
                best = (int(jk), int(js)) if best is None or jump >= back_v else (k, s)
            path[i - 1], state[i - 1] = best
        return path, np.array([self.state_speed[s] for s in state])


class SparseColumn:
    """A column over all N templates held sparsely: ``values`` at the sorted template indices
    ``idx``, and ``fill`` at every other template (``-inf`` when ``idx`` covers the map)."""

    __slots__ = ('idx', 'values', 'fill', 'n', '_seeds', '_ratios')

    def __init__(self, idx: np.ndarray, values: np.ndarray, fill: float, n: int) -> None:
        self.idx, self.values, self.n = idx, values, int(n)
        self.fill = float(fill) if idx.shape[0] < n else -np.inf
        self._seeds = None
        self._ratios: dict = {}  # ratio_at per (k, r): the window asks again every frame

    def seeds(self, log_eps: float) -> 'SparseColumn':
        """The templates whose emission can start a path above the jump level: within
        ``-log eps`` of the column's best (any other one, entered by the jump, stays below
        it). Used for the columns before the newest one in ``sparse_viterbi``."""
        if self._seeds is None:
            keep = self.values > self.values.max() + log_eps
            self._seeds = SparseColumn(self.idx[keep], self.values[keep], self.fill, self.n)
            self._seeds.fill = self.fill
        return self._seeds

    @property
    def n_fill(self) -> int:
        return self.n - self.idx.shape[0]

    def at(self, k: int) -> float:
        p = int(np.searchsorted(self.idx, k))
        if p < self.idx.shape[0] and self.idx[p] == k:
            return float(self.values[p])
        return self.fill

    def at_many(self, ks: np.ndarray) -> np.ndarray:
        """``at`` of every template in ``ks`` (one search for all of them)."""
        if not self.idx.shape[0]:
            return np.full(ks.shape, self.fill)
        p = np.minimum(np.searchsorted(self.idx, ks), self.idx.shape[0] - 1)
        return np.where(self.idx[p] == ks, self.values[p], self.fill)

    def argmax(self) -> int:
        p = int(np.argmax(self.values))
        if self.values[p] >= self.fill:
            return int(self.idx[p])
        listed = np.zeros(self.n, bool)  # a template outside idx is the best (rare)
        listed[self.idx] = True
        return int(np.argmin(listed))

    def max(self) -> float:
        return max(float(self.values.max()), self.fill)

    def max_outside(self, k: int, r: int) -> float:
        """``hmm.max_outside``: the largest value outside ``[k - r, k + r]``."""
        lo, hi = max(0, k - r), min(self.n, k + r + 1)
        a, b = np.searchsorted(self.idx, lo), np.searchsorted(self.idx, hi)
        out = -np.inf
        if a > 0:
            out = float(self.values[:a].max())
        if b < self.idx.shape[0]:
            out = max(out, float(self.values[b:].max()))
        fill_outside = self.n_fill - ((hi - lo) - (b - a))
        if fill_outside > 0:
            out = max(out, self.fill)
        return out

    def ratio_at(self, k: int, r: int) -> float:
        """``hmm.ratio_at`` (a column's values do not change: computed once per (k, r))."""
        key = (k, r)
        got = self._ratios.get(key)
        if got is None:
            outside = self.max_outside(k, r)
            got = 1.0 if not np.isfinite(outside) or outside == 0.0 else \
                float(self.at(k) / outside)
            self._ratios[key] = got
        return got


def sparse_viterbi(cols: list, v_max: int, eps: float, step_cost: np.ndarray | None = None,
                   segments=None):
    """``hmm.viterbi`` over sparse columns (oldest first): returns ``(path, score columns)``.
    ``segments`` (``core/map/segments.py``): no step from one segment into the next.

    A template outside a column's set has that column's ``fill`` emission. Scores are kept
    for the templates whose score is above the jump level ``best + log eps`` (the jump from
    the best template reaches every template at that level, so below it a template's own
    past does not count) and for the column's own set; every other template's score is one
    number per column, the background ``fill + jump level`` (the jump, or its background
    predecessor)."""
    log_eps = float(np.log(eps))
    n = cols[0].n
    sc = np.zeros(v_max + 1) if step_cost is None else np.asarray(step_cost, float)
    sc_best = float(sc.max())
    first = cols[0]
    scores = [SparseColumn(first.idx, first.values.copy(), first.fill, n)]
    jumps = []
    steps = np.arange(v_max + 1)
    if segments is not None and segments.single:
        segments = None
    for i in range(1, len(cols)):
        prev, col = scores[-1], cols[i]
        # only the newest column's every score is read afterwards; before it, a template
        # needs a score if it can be above the jump level: a seed or a live one's successor
        starts = col.seeds(log_eps).idx if i < len(cols) - 1 else col.idx
        g_pos = int(np.argmax(prev.values))
        best_prev = float(prev.values[g_pos])
        jump = best_prev + log_eps
        jumps.append((int(prev.idx[g_pos]), jump))
        pv = prev.values
        live = pv > jump
        a_idx, a_val = prev.idx[live], pv[live]
        # every live template's successors u = a + d with their candidate a's score + sc[d]
        succ = (a_idx[:, None] + steps[None, :]).ravel()
        cand = (a_val[:, None] + sc[None, :]).ravel()
        if segments is not None and succ.shape[0]:  # a step stays in its segment
            src = np.repeat(a_idx, steps.shape[0])
            inside = succ < n
            inside[inside] = segments.first[succ[inside]] == segments.first[src[inside]]
            succ, cand = succ[inside], cand[inside]
        elif succ.shape[0] and succ[-1] >= n:  # a_idx is sorted: only the map's end overflows
            inside = succ < n
            succ, cand = succ[inside], cand[inside]
        # the sorted union of the starts and the successors (np.unique's work, in fewer
        # steps: this loop runs S_max times a frame over a few templates each)
        u = np.concatenate((starts, succ))
        u.sort()
        if u.shape[0] > 1:
            first_of = np.empty(u.shape[0], bool)
            first_of[0] = True
            np.not_equal(u[1:], u[:-1], out=first_of[1:])
            u = u[first_of]
        pos = np.searchsorted(col.idx, u)
        pos_c = np.minimum(pos, max(col.idx.shape[0] - 1, 0))
        listed = col.idx[pos_c] == u if col.idx.shape[0] else np.zeros(u.shape, bool)
        e = np.where(listed, col.values[pos_c], col.fill)
        # each template's best in-window live predecessor and how many there are: the
        # successors scattered onto their place in u (every successor is in u)
        local = np.full(u.shape[0], -np.inf)
        if succ.shape[0]:
            at = np.searchsorted(u, succ)
            np.maximum.at(local, at, cand)
            found = np.bincount(at, minlength=u.shape[0])
        else:
            found = np.zeros(u.shape[0], np.int64)
        background = prev.fill if prev.n_fill > 0 else -np.inf
        # a predecessor in the window (min(u, v_max) + 1 of them exist) that is not live is
        # worth at most the jump: the jump below covers it
        reach = u if segments is None else u - segments.first[u]
        np.maximum(local, min(background, jump) + sc_best, out=local,
                   where=found < np.minimum(reach, v_max) + 1)
        values = e + np.maximum(local, jump)
        fill = col.fill + max(background + sc_best, jump)
        scores.append(SparseColumn(u, values, fill, n))
    # backtrack
    tau = len(cols)
    path = np.empty(tau, np.int64)
    path[-1] = scores[-1].argmax()
    back_d = steps[::-1]
    for i in range(tau - 1, 0, -1):
        k = int(path[i])
        prev = scores[i - 1]
        g, jump = jumps[i - 1]
        room = k if segments is None else k - int(segments.first[k])
        ds = back_d[v_max - min(v_max, room):]  # the smallest j = k - d first, as hmm.viterbi
        vals = prev.at_many(k - ds) + sc[ds]
        b = int(np.argmax(vals))  # the first maximum: the smallest j among ties
        best_v, best_j = float(vals[b]), k - int(ds[b])
        path[i - 1] = g if jump > best_v or (jump == best_v and g < best_j) else best_j
    return path, scores


class SparseWindow:
    """``MPFEngine.push`` for the paper's window model over sparse emission columns."""

    def __init__(self, n: int, config: EngineConfig, segments=None) -> None:
        self.n, self.config = n, config
        self.segments = None if segments is None or segments.single else segments
        self._step_cost = step_costs(config)
        self._hindsight = new_hindsight(config)
        self.reset()

    def reset(self) -> None:
        cfg = self.config
        self._cols: list = [None] * cfg.s_max
        self._keep = np.zeros((cfg.s_max, len(cfg.methods)))
        self._col_quality = np.ones(cfg.s_max)
        self._count = 0
        self._frame = -1
        self.evidence_seen = 0.0  # frames since the reset (the window model counts 1 each)
        self.final = None
        self.confidence_evidence = 1.0  # as MPFEngine.confidence_evidence
        self.previous = None  # the previous frame's match (accept_continuity)
        if self._hindsight is not None:
            self._hindsight.reset()

    def sequence_start(self, col_quality: np.ndarray) -> int:
        return MPFEngine.sequence_start(self, col_quality)

    def push(self, col: SparseColumn, keep: np.ndarray) -> MatchResult:
        cfg = self.config
        self._frame += 1
        slot = self._frame % cfg.s_max
        self._cols[slot] = col
        self._keep[slot] = keep
        self.evidence_seen += 1.0
        self._col_quality[slot] = col.ratio_at(col.argmax(), cfg.r_window)
        self._count = min(self._count + 1, cfg.s_max)
        if self._count < cfg.s_min:
            self.previous = None
            return MatchResult(frame=self._frame, status=NOT_LOCALIZED)
        order = [(self._frame - self._count + 1 + i) % cfg.s_max for i in range(self._count)]
        start = self.sequence_start(self._col_quality[order])
        em = [self._cols[o] for o in order[start:]]
        path, scores = sparse_viterbi(em, cfg.v_max, cfg.eps, self._step_cost,
                                      self.segments)
        final = self.final = scores[-1]
        match = int(path[-1])
        speed = float(path[-1] - path[-2]) if len(path) > 1 else float('nan')
        if cfg.quality_measure == 'sequence':
            outside = final.max_outside(match, cfg.r_window)
            quality = 1.0 if not np.isfinite(outside) else \
                float(np.exp(-(final.at(match) - outside)))
        else:
            values = em if cfg.quality_source == 'emission' else scores
            quality = float(np.mean([values[i].ratio_at(int(path[i]), cfg.r_window)
                                     for i in range(len(path))]))
        quality, evidence = discounted(cfg, path, quality)
        conf_evidence, rate = hindsight_evidence(
            self._hindsight, self._frame, match, path, evidence,
            cfg.past_gate(self.evidence_seen))
        self.confidence_evidence = conf_evidence
        confidence = sparse_confidence(final, match, cfg.confidence_radius,
                                       cfg.confidence_temperature, conf_evidence,
                                       self.segments)
        previous, self.previous = self.previous, match
        return localized_result(cfg, self._frame, match, quality, confidence, path,
                                self._keep[order[start:]], speed, self.evidence_seen, previous,
                                revision_rate=rate)


def sparse_confidence(final: SparseColumn, match: int, r: int, temperature: float,
                      evidence: float, segments=None) -> float:
    """``confidence.posterior_confidence`` over a sparse score column (its window ends at
    the match's segment, ``segments``)."""
    top = final.at(match)
    scale = evidence / temperature
    z = np.exp((final.values - top) * scale)
    zf = float(np.exp((final.fill - top) * scale)) if final.n_fill > 0 else 0.0
    lo, hi = max(0, match - r), min(final.n, match + r + 1)
    if segments is not None:
        first, last = segments.bounds(match)
        lo, hi = max(lo, first), min(hi, last + 1)
    a, b = np.searchsorted(final.idx, lo), np.searchsorted(final.idx, hi)
    near = float(z[a:b].sum()) + zf * ((hi - lo) - (b - a))
    total = float(z.sum()) + zf * final.n_fill
    if not np.isfinite(total) or total <= 0.0:
        return 0.0
    return float(min(1.0, near / total))

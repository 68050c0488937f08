"""The hypothesis that the robot is at none of the map's places: off the route (a detour, a
stretch the map lacks, past the end of the map).

Every state of the velocity-state filter (``hmm.SpeedFilter``) is a place of the map, so
the filter's posterior is always *relative*: when the robot walks where the map has nothing,
the least bad place still collects all the mass (a path stuck at the end of a segment, or
the template that looks most like the unknown place), at a confidence of 1. ``OffRoute`` is
one more state, outside the map:

* it is entered by every path that steps past the end of a segment, at that path's own
  score (the robot drove on beyond the mapped stretch), and from the map's best state at the
  cost of a jump (``eps``: the robot left the route anywhere);
* its emission is a fixed ``level`` per frame of evidence: it explains any frame as well as
  a template that matches it at that level. A path along the route matches its frames
  better and wins; where no sequence of templates does, the off-route state keeps the mass;
* the map's states are entered from it at ``1 / N`` each (the robot comes back somewhere:
  leaving it is a relocalisation without the jump's ``eps``).

Its score fades with the filter's memory like every other state's.

ROS-free; numpy only.
"""

from __future__ import annotations

import math

import numpy as np


class OffRoute:
    """The off-route state's score over the last ``history`` frames.

    ``level``: its emission per frame of evidence (a log observation, <= 0: what the
    emission of a template that matches the frame only that well would be); ``log_enter``:
    the log cost of entering it from the map's best state (``log eps``); ``log_return``:
    that of entering one of the map's templates from it (``-log N``); ``memory``: the
    filter's fade per frame."""

    def __init__(self, level: float, log_enter: float, log_return: float, memory: float,
                 history: int) -> None:
        if not (math.isfinite(level) and level <= 0.0):
            raise ValueError(f'off-route level: expected a finite log observation <= 0, got '
                             f'{level}')
        self.level, self.log_enter = float(level), float(log_enter)
        self.log_return = float(log_return)
        self.memory, self.history = float(memory), int(history)
        self.reset()

    def reset(self) -> None:
        self.t = -1
        self.scores = np.full(self.history, -np.inf)

    def step(self, best_prev: float, walked: float = -np.inf, weight: float = 1.0) -> float:
        """The newest frame: ``best_prev`` is the map's best state score at the frame before
        (-inf at the first frame: the robot starts on the route), ``walked`` the best score
        of a path that stepped past the end of a segment into this frame (before its
        emission); ``weight`` the frame's evidence (``motion.evidence_weight``)."""
        self.t += 1
        if self.t == 0:
            score = -np.inf
        else:
            prev = self.scores[(self.t - 1) % self.history]
            score = max(prev, best_prev + self.log_enter)
            if np.isfinite(score):
                score *= self.memory ** weight
            score = max(score, walked * self.memory ** weight if np.isfinite(walked)
                        else -np.inf)
            if np.isfinite(score):
                score += weight * self.level
        self.scores[self.t % self.history] = score
        return score

    def previous(self, back: int = 1) -> float:
        """The score ``back`` frames before the newest (-inf before the first)."""
        if back > self.t or back >= self.history:
            return -np.inf
        return float(self.scores[(self.t - back) % self.history])

    @property
    def score(self) -> float:
        return self.previous(0) if self.t >= 0 else -np.inf


def entry_table(entries) -> tuple[np.ndarray, np.ndarray]:
    """Each state's ``(step, log cost)`` pairs (``SpeedFilter.entries``) as two
    ``(states, E)`` arrays (steps padded with -1, costs with -inf)."""
    width = max(len(e) for e in entries)
    steps = np.full((len(entries), width), -1)
    costs = np.full((len(entries), width), -np.inf)
    for i, e in enumerate(entries):
        for j, (d, c) in enumerate(e):
            steps[i, j], costs[i, j] = d, c
    return steps, costs


def walk_costs(table: tuple[np.ndarray, np.ndarray], room: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """``(near, cost)``: the templates from which some step walks past the end of their
    segment (``room``: how far each template is from its segment's end), and for each state
    ``(states, len(near))`` the best log cost of such a step from there (``-inf``: none);
    ``table`` from ``entry_table``."""
    steps, costs = table
    near = np.flatnonzero(room < steps.max())
    over = steps[:, :, None] > room[near][None, None, :]
    return near, np.where(over, costs[:, :, None], -np.inf).max(axis=1)


def walked_off(kept: np.ndarray, near: np.ndarray, cost: np.ndarray) -> float:
    """The best score with which a path steps past the end of its segment this frame:
    ``kept`` ``(states, K)`` the scores each state is entered with (``SpeedFilter.entered``),
    ``near`` and ``cost`` from ``walk_costs`` over the same K templates."""
    if near.size == 0:
        return -np.inf
    return float((kept[:, near] + cost).max())


def off_probability(final: np.ndarray, off: float, scale: float, rest: float = 0.0) -> float:
    """The posterior probability of the off-route state beside the map's ``final`` scores,
    read at ``scale`` (evidence / temperature, as the confidence reads them). ``rest``: the
    weight of templates ``final`` does not hold (the fast path's inactive ones), relative to
    the best of ``final``."""
    if not np.isfinite(off):
        return 0.0
    best = float(np.max(final))
    top = max(best, float(off))
    z_off = math.exp((off - top) * scale)
    total = float(np.exp((np.asarray(final, np.float64) - top) * scale).sum()) + z_off + \
        rest * math.exp((best - top) * scale)
    return z_off / total if total > 0 else 0.0


def frame_evidence(emission: np.ndarray, template: int, radius: int, segments=None,
                   idx: np.ndarray | None = None) -> float:
    """How well the newest frame alone matches ``template``: its ``emission`` there, the best
    within ``radius`` templates in the template's segment (``decision.decide`` holds it
    against the off-route level). ``idx``: the templates ``emission`` scores, sorted (the
    fast path's active set; None: all); -inf where none of them is near."""
    lo, hi = template - radius, template + radius
    if segments is not None:
        a, b = segments.bounds(template)
        lo, hi = max(lo, a), min(hi, b)
    if idx is None:
        lo, hi = max(0, lo), min(emission.shape[0] - 1, hi)
        return float(emission[lo:hi + 1].max()) if hi >= lo else -np.inf
    near = (idx >= lo) & (idx <= hi)
    return float(emission[near].max()) if near.any() else -np.inf


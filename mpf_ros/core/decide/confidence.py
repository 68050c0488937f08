"""How sure the engine is of its match: the posterior confidence of the newest frame (the
mass within the confidence radius) and the discounts of its evidence (a path that stood
still, a matcher that keeps revising itself), the paper's quality margin beside them.

ROS-free; numpy only.
"""

from __future__ import annotations

import math

import numpy as np

from mpf_ros.core.config import EngineConfig
from mpf_ros.core.sequence.hmm import max_outside


def window_mode(final: np.ndarray, r_window: int, temperature: float,
                evidence: float = 1.0, idx: np.ndarray | None = None, n: int | None = None,
                rest: float = 0.0, segments=None) -> int:
    """The template whose ``[k - R, k + R]`` window holds the most posterior mass
    (``posterior_confidence``'s posterior): the report most likely to be within R templates
    of the robot, so the one of highest confidence. Ties go to the smallest index.

    ``idx``: the sorted templates ``final`` scores, of ``n`` (the fast path's active set;
    None: all of them), the others in a window counted at ``rest`` times the best's
    weight each; returns the position in ``idx``. ``segments``: a window ends at its
    template's segment (``core/map/segments.py``)."""
    z = np.exp((final - final.max()) * (evidence / temperature))
    cum = np.concatenate(([0.0], np.cumsum(z)))
    if idx is None:
        idx, n = np.arange(final.shape[0]), final.shape[0]
    lo, hi = np.maximum(0, idx - r_window), np.minimum(n, idx + r_window + 1)
    if segments is not None and not segments.single:
        lo, hi = np.maximum(lo, segments.first[idx]), np.minimum(hi, segments.last[idx] + 1)
    a, b = np.searchsorted(idx, lo), np.searchsorted(idx, hi)
    mass = cum[b] - cum[a] + rest * ((hi - lo) - (b - a))
    return int(np.argmax(mass))


def posterior_confidence(final: np.ndarray, match: int, r_window: int, temperature: float,
                         evidence: float = 1.0, segments=None, off: float = -np.inf) -> float:
    """Posterior probability that the robot is within +-R templates of ``match``.

    ``final`` are the best accumulated log scores of every template at the newest frame (a
    max-marginal of the sequence). Read as log-likelihoods at ``temperature`` T, the
    posterior of template k is ``exp(final_k / T) / sum_j exp(final_j / T)``; the confidence is
    its mass in ``[match - R, match + R]``, in [0, 1]. ``evidence`` in (0, 1] scales the
    scores' differences (a sequence that counts as fewer independent frames, see
    ``confidence.discount_stationary``). The summed log observations are not true
    log-likelihoods (methods and frames are correlated), which T absorbs: it is fitted once,
    with leave-one-dataset-out (docs/algorithm.md), so that the confidence is calibrated.
    ``segments`` (``core/map/segments.py``): the window ends at ``match``'s segment (the
    template across a boundary is not a neighbouring place), and on a map with positions
    it holds the templates of the same place elsewhere too (``Segments.twins``). ``off``:
    the score of the off-route state (``core/sequence/offroute.py``), whose mass counts in
    the total.
    """
    z = (final - final[match]) * (evidence / temperature)
    np.exp(z, out=z)
    lo, hi = max(0, match - r_window), min(final.shape[0], match + r_window + 1)
    near = 0.0
    if segments is not None and not segments.trivial:
        a, b = segments.bounds(match)
        lo, hi = max(lo, a), min(hi, b + 1)
        # ... and the same place elsewhere on a map with positions (a second lap)
        near = float(z[segments.twins(match, r_window, lo, hi - 1)].sum())
    total = float(z.sum())
    if np.isfinite(off):
        total += math.exp(min((off - final[match]) * (evidence / temperature), 700.0))
    if not np.isfinite(total) or total <= 0.0:
        return 0.0
    return float(min(1.0, (z[lo:hi].sum() + near) / total))


def sequence_quality(final: np.ndarray, match: int, r_window: int) -> float:
    """Sequence-level confidence (beyond the paper): the margin of the best whole path over the
    best path that ends more than R templates away from it. ``final`` are the accumulated
    Viterbi scores of the newest column (sums of log observations). The gap ``g >= 0`` is
    returned as ``exp(-g)`` in (0, 1], so that LOWER is better as for the paper's quality;
    1.0 means no margin at all."""
    outside = max_outside(final, match, r_window)
    if not np.isfinite(outside):
        return 1.0
    return float(np.exp(-(final[match] - outside)))


def discounted(cfg: EngineConfig, path, quality: float, weights=None,
               speed: float = float('nan')) -> tuple[float, float]:
    """``(quality, evidence share)`` after the stationary discount (``discount_stationary``,
    with the share computed once: the confidence scales by it too). With
    ``stationary_by_evidence``, while the newest state stands still (``speed`` 0) the path's
    length is counted as the frames of evidence its frames held (``weights``,
    ``view_evidence``): a robot that stopped learns nothing new and loses nothing, so its
    confidence is the one it had when it stopped. Once it moves on, every frame counts
    again: the few moving frames since the stop are what place it."""
    evidence = 1.0
    if cfg.stationary_discount > 0:
        frames = float(np.sum(weights)) if cfg.stationary_by_evidence and \
            weights is not None and speed == 0.0 else None
        evidence = evidence_share(path, cfg.stationary_discount, frames)
        if 0.0 < quality < 1.0:
            quality = float(quality ** evidence)
    return quality, evidence


def continues(previous: int | None, match: int, speed: float, places=None) -> bool:
    """Whether ``match`` continues the previous frame's match ``previous`` (None: there was
    none) at ``speed`` templates per frame, to within one template: the model's own jitter of
    one step. A frame at which the estimate moved otherwise is a revision of where the robot
    is (or the first frame of a speed change) that no later frame has confirmed yet.
    ``places`` (``core/map/segments.py``, a map with positions): the continued place may be
    the same place on another lap."""
    if previous is None or not math.isfinite(speed):
        return False
    if abs((match - previous) - speed) <= 1.0:
        return True
    ahead = int(round(previous + speed))
    return places is not None and 0 <= ahead < places.n and \
        places.same_place(ahead, match, 1)


class Hindsight:
    """How often the engine's own matches are revised by what it sees next (beyond the paper).

    The match reported at frame t is checked ``lag`` frames later against the best path then,
    which places frame t again with the evidence of the frames since: it counts as revised
    when the two differ by more than ``radius`` templates (the confidence radius: the report
    said the robot was within it). ``rate`` is the revised share of the checked reports, an
    exponential average over about ``horizon`` of them (all of them while fewer have been
    checked; 0 before the first check). Once as many reports that could be accepted
    (``eligible``: past the evidence gate, ``accept_min_evidence``) have been checked as the
    start's reports before them (weighted alike by the average), the rate is over those
    reports only: the first frames of a traverse are matched before the sequence has a memory
    and are revised as a matter of course, which says nothing about the margins of the
    reports that are accepted. Until then the rate is over all checked reports, the start's
    included (a traverse whose start kept moving is not trusted at once: the first frames
    past the gate would otherwise be accepted on no record at all, and one or two checks of
    them are no record either: a lost start followed by a few unrevised reports had its
    first wrong match accepted with the start set aside after one check). A matcher
    that often moves its own past reports is
    one whose score margins overstate the evidence (a changed viewpoint, broken methods), so
    the confidence counts its score differences by ``1 - rate`` of their face value, as the
    stationary discount counts a path that stood still (``confidence.discounted``). Reports that
    hindsight keeps are not proof of being right (a smoothly tracked near-miss stays on the
    path), which is why the temperature is still fitted on ground truth (docs/algorithm.md)."""

    def __init__(self, lag: int, radius: int, horizon: float) -> None:
        self.lag = int(lag)
        self.radius = int(radius)
        self.decay = 1.0 - 1.0 / float(horizon)
        #: where the map is one place twice (``Segments.same_place``): not a revision
        self.places = None
        self.reset()

    def reset(self) -> None:
        self._reports = np.full(self.lag + 1, -1, np.int64)  # match per frame (ring), -1: none
        self._frames = np.full(self.lag + 1, -1, np.int64)
        self._eligible = np.zeros(self.lag + 1, bool)
        self._revised = self._checked = 0.0  # every checked report
        self._revised_e = self._checked_e = 0.0  # the eligible ones

    @property
    def rate(self) -> float:
        start = self._checked - self._checked_e  # the start's checked reports (averaged)
        if self._checked_e > 0 and self._checked_e >= start:
            return self._revised_e / self._checked_e
        return self._revised / self._checked if self._checked > 0 else 0.0

    def update(self, frame: int, match: int | None, path, eligible: bool = True) -> float:
        """Frame ``frame``'s report (``match``, None when not localized; ``eligible``: it
        could be accepted) and its best path ``path`` (oldest first): checks the report of
        ``frame - lag`` against it, keeps this one, and returns the updated ``rate``."""
        old = frame - self.lag
        slot = old % (self.lag + 1)
        if match is not None and old >= 0 and self._frames[slot] == old and \
                self._reports[slot] >= 0 and len(path) > self.lag:
            now, then = int(path[-1 - self.lag]), int(self._reports[slot])
            revised = float(abs(now - then) > self.radius and not (
                self.places is not None and self.places.same_place(now, then, self.radius)))
            self._revised = self.decay * self._revised + revised
            self._checked = self.decay * self._checked + 1.0
            if self._eligible[slot]:
                self._revised_e = self.decay * self._revised_e + revised
                self._checked_e = self.decay * self._checked_e + 1.0
        slot = frame % (self.lag + 1)
        self._frames[slot] = frame
        self._reports[slot] = -1 if match is None else int(match)
        self._eligible[slot] = bool(eligible)
        return self.rate


def new_hindsight(cfg: EngineConfig) -> Hindsight | None:
    """The ``Hindsight`` of a configuration (None with ``hindsight_frames`` 0)."""
    if cfg.hindsight_frames <= 0:
        return None
    return Hindsight(cfg.hindsight_frames, cfg.confidence_radius, cfg.hindsight_horizon)


def hindsight_evidence(hindsight: Hindsight | None, frame: int, match: int, path,
                       evidence: float, eligible: bool = True) -> tuple[float, float]:
    """``(evidence after the hindsight discount, revision rate)`` for a localized frame
    (``hindsight.update``); ``(evidence, NaN)`` without hindsight. A frame that is not
    localized needs no call: its report is simply missing when its turn to be checked
    comes. ``eligible``: whether this report could be accepted (``accept_min_evidence``
    frames of evidence seen); the rate is over those once one of them has been checked
    (``Hindsight``)."""
    if hindsight is None:
        return evidence, float('nan')
    rate = hindsight.update(frame, match, path, eligible)
    return evidence * (1.0 - rate), rate


def evidence_share(path, c: float, frames: float | None = None) -> float:
    """``min(1, k / (c * tau))`` for a path of tau frames over k distinct templates;
    ``frames``: tau counted as that many frames of evidence instead (1 when there is none:
    a path that saw nothing new is not discounted below what one frame would be)."""
    tau = len(path) if frames is None else max(1.0, float(frames))
    if len(path) == 0:
        return 1.0
    return min(1.0, len(set(int(p) for p in path)) / (c * tau))


def discount_stationary(quality: float, path, c: float) -> float:
    """Confidence of a sequence by the places it saw (beyond the paper).

    A sequence of tau frames whose path stays on one template (the robot stood at a station
    or a traffic light while the reference traverse moved on) is one observation repeated
    tau times, not tau independent ones, yet its margin grows with tau as if it were. With k
    distinct templates on the path, the evidence is counted as ``f = min(1, k / (c * tau))``
    of the sequence: ``quality ** f`` (for the sequence measure, ``exp(-f * margin)``), so a
    path that moves at ``c`` templates per frame or faster is unchanged. Qualities >= 1 (no
    margin) are left as they are."""
    if len(path) == 0 or not 0.0 < quality < 1.0:
        return quality
    return float(quality ** evidence_share(path, c))


def rest_weight(z_pure: np.ndarray, n_active: int, n: int) -> float:
    """The fast path's posterior weight of each of the ``n - n_active`` templates outside its
    active set: the mean of the sampled templates outside the candidates and beam,
    ``z_pure`` (0 when every template is active)."""
    if n > n_active and z_pure.size:
        return float(z_pure.mean())
    return 0.0


def sparse_window_mode(final: np.ndarray, idx: np.ndarray, pure: np.ndarray, evidence: float,
                       n: int, radius: int, temperature: float, segments=None) -> int:
    """``window_mode`` over all ``n`` templates from the scores ``final`` of the sorted
    active ones ``idx`` (``pure``: those sampled only): the position in ``idx`` of the
    template whose +-``radius`` window holds the most mass, every template outside the set
    at ``rest_weight``."""
    scale = evidence / temperature
    rest = rest_weight(np.exp((final[pure] - final.max()) * scale), idx.shape[0], n)
    return window_mode(final, radius, temperature, evidence, idx, n, rest, segments)


def sparse_posterior_confidence(final: np.ndarray, idx: np.ndarray, pure: np.ndarray, pos: int,
                                evidence: float, n: int, radius: int,
                                temperature: float, segments=None,
                                off: float = -np.inf) -> float:
    """``posterior_confidence`` over all ``n`` templates of the match at position ``pos`` of
    the active set ``idx``: the active templates exactly, the others as the sampled
    templates outside the candidates and beam (``pure``) stand for them."""
    z = np.exp((final - final[pos]) * (evidence / temperature))
    match = int(idx[pos])
    lo, hi = match - radius, match + radius
    near = (idx >= lo) & (idx <= hi)
    if segments is not None and not segments.trivial:
        a, b = segments.bounds(match)
        lo, hi = max(lo, a), min(hi, b)
        near = ((idx >= lo) & (idx <= hi)) | np.isin(idx, segments.twins(match, radius, lo, hi))
    rest = rest_weight(z[pure], idx.shape[0], n)
    total = float(z.sum()) + (n - idx.shape[0]) * rest
    if np.isfinite(off):  # the off-route state (core/sequence/offroute.py)
        total += math.exp(min((off - final[pos]) * (evidence / temperature), 700.0))
    if not np.isfinite(total) or total <= 0.0:
        return 0.0
    return float(min(1.0, z[near].sum() / total))

"""The engine's belief over the map at the newest frame, and what the decision reads from it:
the probability that the robot is within a few templates of a place, and the interval of
templates that holds it with a stated probability.

ROS-free; numpy only.
"""

from __future__ import annotations

import numpy as np

#: The probability the published interval claims to hold the true place with.
INTERVAL_LEVEL = 0.95
#: The interval reads the posterior at this many times the confidence's temperature. The
#: confidence's temperature was chosen for the tail that acceptance reads (>= .99 within the
#: confidence radius, behind the engine's gates); read at that temperature the posterior's
#: 95 % intervals held the true place on as few as .71 of a run's frames (Corridor). Chosen
#: from 1, 1.5, 2 and 4 by the worst run's distance from the claimed level
#: (``python -m experiments.interval_study``, results/trust/interval_study.json): 2 on all
#: three datasets; leave-one-dataset-out, 2 with Gardens Point or Nordland held out and 1.5
#: with the Corridor held out, whose held-out worst runs are then .050, .045 and .091 from
#: the level (.095, .041 and .243 at the confidence's own temperature). Most runs over-cover
#: at 2 (the intervals are conservative); the Corridor's hardest runs still under-cover.
INTERVAL_TEMPERATURE = 2.0


class Belief:
    """A posterior over the ``N`` templates of a map, from non-negative ``weights`` ``(N,)``
    (``exp`` of the engine's final log scores at its confidence temperature), or from their
    logarithms (``from_log``), kept as their cumulative sum so that the mass of any stretch
    costs two look-ups. The weights and their sum are made when first read: a frame whose
    decision reads only the tempered belief (``tempered``) pays for one of them, not two.

    ``lo``, ``hi``: the belief is restricted to templates ``lo .. hi`` (inclusive; others
    hold no mass): what is left of it once the robot is known to be in that stretch.
    ``segments`` (``core/map/segments.py``): the mass near a template and its interval end
    at its segment (the template across a boundary is not a neighbouring place).
    ``off``: the log weight of the off-route state (``core/sequence/offroute.py``, on the
    scale of ``logw``; -inf: none): ``mass`` counts it in the total, the interval is read
    given that the robot is on the route.
    """

    __slots__ = ('n', '_w', '_logw', '_cum', 'lo', 'hi', 'segments', 'off')

    def __init__(self, weights: np.ndarray | None, lo: int = 0, hi: int | None = None,
                 logw: np.ndarray | None = None, segments=None, off: float = -np.inf) -> None:
        w = np.asarray(weights if logw is None else logw, np.float64)
        if w.ndim != 1 or w.size == 0:
            raise ValueError(f'belief: expected (N,) weights, got shape {w.shape}')
        self.n = int(w.size)
        self._w, self._logw = (w, None) if logw is None else (None, w)
        self._cum = None
        self.lo = max(0, int(lo))
        self.hi = self.n - 1 if hi is None else min(self.n - 1, int(hi))
        self.segments = None if segments is None or segments.trivial else segments
        self.off = float(off)

    @classmethod
    def from_log(cls, logw: np.ndarray, lo: int = 0, hi: int | None = None,
                 segments=None, off: float = -np.inf) -> 'Belief':
        """From log weights (any offset; ``-inf``: no mass)."""
        return cls(None, lo, hi, logw=logw, segments=segments, off=off)

    @classmethod
    def from_scores(cls, final: np.ndarray, scale: float, segments=None,
                    off: float = -np.inf) -> 'Belief':
        """From the final log scores of every template at ``scale`` (evidence / temperature,
        as ``confidence.posterior_confidence`` reads them), and the off-route state's
        score ``off``."""
        f = np.asarray(final, np.float64)
        top = f.max()
        return cls.from_log((f - top) * scale, segments=segments,
                            off=(off - top) * scale if np.isfinite(off) else -np.inf)

    @property
    def off_weight(self) -> float:
        """The off-route state's weight on the scale of ``w``."""
        if not np.isfinite(self.off):
            return 0.0
        top = self._logw.max() if self._logw is not None else 0.0
        return float(np.exp(min(self.off - top, 700.0)))

    @property
    def off_probability(self) -> float:
        """The probability that the robot is off the route."""
        w = self.off_weight
        return w / (w + self.total) if w > 0 else 0.0

    def _near(self, centre: int, lo: int, hi: int) -> float:
        """The mass of templates ``lo .. hi`` in ``centre``'s segment."""
        if self.segments is not None:
            a, b = self.segments.bounds(centre)
            lo, hi = max(lo, a), min(hi, b)
        return self._sum(lo, hi)

    @property
    def w(self) -> np.ndarray:
        if self._w is None:
            self._w = np.exp(self._logw - self._logw.max())
        return self._w

    @property
    def cum(self) -> np.ndarray:
        if self._cum is None:
            cum = np.empty(self.n + 1)
            cum[0] = 0.0
            np.cumsum(self.w, out=cum[1:])
            self._cum = cum
        return self._cum

    def _sum(self, lo: int, hi: int) -> float:
        lo, hi = max(lo, self.lo), min(hi, self.hi)
        return float(self.cum[hi + 1] - self.cum[lo]) if hi >= lo else 0.0

    @property
    def total(self) -> float:
        return self._sum(self.lo, self.hi)

    def mass(self, centre: int, radius: int) -> float:
        """The probability that the robot is within ``radius`` templates of ``centre``
        (0 when the belief holds no mass)."""
        total = self.total
        if not np.isfinite(total) or total <= 0.0:
            return 0.0
        c, r = int(centre), int(radius)
        near = self._near(c, c - r, c + r)
        if self.segments is not None:  # the same place elsewhere (a map with positions)
            a, b = self.segments.bounds(c)
            twins = self.segments.twins(c, r, max(a, c - r), min(b, c + r))
            twins = twins[(twins >= self.lo) & (twins <= self.hi)]
            near += float(self.w[twins].sum())
        return min(1.0, near / (total + self.off_weight))

    def interval(self, centre: int, level: float = INTERVAL_LEVEL) -> tuple[int, int]:
        """The narrowest ``[centre - r, centre + r]`` (clipped to the map and to the centre's
        segment) that holds at least ``level`` of the mass; the whole map when the belief
        holds none, the whole segment when it holds less than ``level``."""
        total = self.total
        c = int(centre)
        if not np.isfinite(total) or total <= 0.0:
            return 0, self.n - 1
        # the mass within r of the centre grows with r: bisect for the smallest r reaching it
        target = level * total * (1.0 - 1e-12)
        lo, hi = 0, self.n - 1
        if self._near(c, c - hi, c + hi) < target:
            r = hi
        else:
            while lo < hi:
                mid = (lo + hi) // 2
                if self._near(c, c - mid, c + mid) >= target:
                    hi = mid
                else:
                    lo = mid + 1
            r = lo
        a, b = (0, self.n - 1) if self.segments is None else self.segments.bounds(c)
        return max(a, c - r), min(b, c + r)

    def tempered(self, factor: float) -> 'Belief':
        """The same posterior at ``factor`` times its temperature (restricted alike)."""
        if factor == 1.0:
            return self
        if self._logw is not None:
            return Belief.from_log(self._logw / float(factor), self.lo, self.hi, self.segments,
                                   self.off / float(factor))
        return Belief(self.w ** (1.0 / float(factor)), self.lo, self.hi,
                      segments=self.segments, off=self.off / float(factor))

    def within(self, lo: int, hi: int) -> 'Belief':
        """This belief given that the robot is within templates ``lo .. hi``."""
        b = Belief.__new__(Belief)
        b.n, b._w, b._logw, b._cum = self.n, self._w, self._logw, self._cum
        b.segments, b.off = self.segments, -np.inf  # on that stretch: not off the route
        b.lo, b.hi = max(self.lo, int(lo)), min(self.hi, int(hi))
        return b

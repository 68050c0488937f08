"""SeqSLAM baseline (Milford and Wyeth, ICRA 2012) in the same streaming framework.

SAD distances of the patch-normalised 64x32 thumbnails; local contrast enhancement of each
query's distance vector over a window of ``enhance_window`` templates; then, for every template
k, the cheapest straight trajectory of ``length`` frames ending at (k, now) with slopes
``v_min .. v_max`` (step ``v_step``) templates per frame. Quality: best score divided by the
best score outside +-R of it (lower = more distinctive), as SeqSLAM does. The enhanced values are
shifted per column to be >= 0 so that the ratio is well defined.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpf_ros.core.sequence.engine import LOCALIZED, NOT_LOCALIZED, MatchResult
from mpf_ros.core.sequence.hmm import local_contrast, ratio_at


@dataclass(frozen=True)
class SeqSLAMConfig:
    length: int = 20
    v_min: float = 0.8
    v_max: float = 1.2
    v_step: float = 0.1
    enhance_window: int = 10
    r_window: int = 10
    min_frames: int = 5
    accept_threshold: float = 0.9


def contrast_enhance(d: np.ndarray, window: int) -> np.ndarray:
    """SeqSLAM's local contrast enhancement (``hmm.local_contrast``), shifted to be >= 0."""
    out = local_contrast(d, window)
    return out - out.min()


class SeqSLAMEngine:
    """Streaming SeqSLAM: ``step({'sad': D})`` -> ``MatchResult``."""

    methods = ('sad',)

    def __init__(self, n_templates: int, config: SeqSLAMConfig = SeqSLAMConfig()) -> None:
        self.config = config
        self.n = n_templates
        self._buf = np.zeros((config.length, n_templates))
        self._velocities = np.arange(config.v_min, config.v_max + 1e-9, config.v_step)
        self.reset()

    def reset(self) -> None:
        self._frame = -1
        self._count = 0

    def step(self, distances) -> MatchResult:
        cfg = self.config
        self._frame += 1
        self._buf[self._frame % cfg.length] = contrast_enhance(
            np.asarray(distances['sad'], float), cfg.enhance_window)
        self._count = min(self._count + 1, cfg.length)
        if self._count < cfg.min_frames:
            return MatchResult(frame=self._frame, status=NOT_LOCALIZED)
        k = np.arange(self.n)
        best = np.full(self.n, np.inf)
        for v in self._velocities:
            score = np.zeros(self.n)
            for t in range(self._count):
                col = self._buf[(self._frame - t) % cfg.length]
                idx = k - int(round(v * t))
                score += np.where(idx >= 0, col[np.maximum(idx, 0)], np.inf)
            np.minimum(best, score, out=best)
        finite = np.isfinite(best)
        if not finite.any():
            best = np.zeros(self.n)
        else:
            best[~finite] = best[finite].max()
        match = int(np.argmin(best))
        # SeqSLAM's ratio, min / min outside +-R; ratio_at takes maxima, so negate both.
        quality = ratio_at(-best, match, cfg.r_window)
        return MatchResult(frame=self._frame, status=LOCALIZED, template=match,
                           quality=quality, accepted=quality <= cfg.accept_threshold,
                           sequence_length=self._count, vote_weights={'sad': 1.0})

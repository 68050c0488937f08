"""SAD: patch-normalised 64x32 greyscale thumbnails compared by mean absolute difference.

Descriptor: ``(H * W,)`` uint8, row-major. Each ``patch`` x ``patch`` block is min-max stretched
to 0..255 (REFERENCE.md section 1); a flat block (max == min) becomes mid-grey 128.
Distance: mean absolute difference over the ``H * W`` pixels, in grey levels.
"""

from __future__ import annotations

import cv2
import numpy as np

from mpf_ros.core.config import SADConfig


def patch_normalise(grey: np.ndarray, patch: int) -> np.ndarray:
    """Min-max stretch every ``patch`` x ``patch`` block of ``grey`` to 0..255 (uint8)."""
    h, w = grey.shape
    blocks = grey.astype(np.float32).reshape(h // patch, patch, w // patch, patch)
    lo = blocks.min(axis=(1, 3), keepdims=True)
    hi = blocks.max(axis=(1, 3), keepdims=True)
    span = hi - lo
    flat = span == 0
    out = np.where(flat, 128.0, (blocks - lo) * 255.0 / np.where(flat, 1.0, span))
    return np.rint(out).astype(np.uint8).reshape(h, w)


def sad_descriptor(small_grey: np.ndarray, cfg: SADConfig) -> np.ndarray:
    """``small_grey``: ``(cfg.height, cfg.width)`` uint8 -> ``(height * width,)`` uint8."""
    return patch_normalise(small_grey, cfg.patch).ravel()


class SADMatcher:
    """Exact L1 distances from one query to all N uint8 templates.

    OpenCV's SIMD absdiff runs over cache-sized chunks of the template matrix against a tile
    of repeated query rows, so the templates are read once per frame.
    """

    name = 'sad'
    chunk = 512

    def __init__(self, templates: np.ndarray) -> None:
        self.templates = np.ascontiguousarray(templates, dtype=np.uint8)
        n, d = self.templates.shape
        rows = min(self.chunk, max(n, 1))
        self._tile = np.empty((rows, d), np.uint8)
        self._diff = np.empty((rows, d), np.uint8)
        self._sums = np.empty(n, np.int32)

    def reset(self) -> None:
        """SAD keeps no per-traverse state."""

    def distances(self, desc: np.ndarray) -> np.ndarray:
        """``desc``: ``(D,)`` uint8 -> ``(N,)`` float64 mean absolute difference."""
        n, d = self.templates.shape
        self._tile[:] = desc.reshape(1, d)
        for a in range(0, n, self.chunk):
            b = min(n, a + self.chunk)
            diff = self._diff[:b - a]
            cv2.absdiff(self.templates[a:b], self._tile[:b - a], diff)
            self._sums[a:b] = cv2.reduce(diff, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel()
        return self._sums.astype(np.float64) / d

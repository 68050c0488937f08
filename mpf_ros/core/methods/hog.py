"""HOG: histogram of oriented gradients of a 640x320 greyscale image, compared by cosine.

The descriptor is the Dalal-Triggs layout that ``skimage.feature.hog`` computes with
``orientations=9, pixels_per_cell=(32, 32), cells_per_block=(2, 2), block_norm='L2-Hys'``:
central-difference gradients (zero on the border), unsigned orientation in [0, 180) hard-binned
into 9 bins, per-cell mean magnitude, 2x2-cell blocks with a 1-cell stride, L2-Hys
normalisation (clip at 0.2). For 640x320 that is 9 x 19 blocks x 36 = 6156 values, float32,
ordered (block row, block col, cell row, cell col, bin). The test suite checks it against
scikit-image; this vectorised version is about ten times faster.
"""

from __future__ import annotations

import cv2
import numpy as np

from mpf_ros.core.config import HOGConfig


def hog_descriptor(grey: np.ndarray, cfg: HOGConfig) -> np.ndarray:
    """``grey``: ``(cfg.height, cfg.width)`` uint8 or float -> ``(cfg.length,)`` float32."""
    img = grey.astype(np.float32)
    if grey.dtype == np.uint8:
        img *= np.float32(1.0 / 255.0)
    g_row = np.zeros_like(img)
    g_col = np.zeros_like(img)
    g_row[1:-1, :] = img[2:, :] - img[:-2, :]
    g_col[:, 1:-1] = img[:, 2:] - img[:, :-2]
    mag = cv2.magnitude(g_col, g_row)
    ori = np.arctan2(g_row, g_col)
    ori *= np.float32(180.0 / np.pi)
    ori[ori < 0] += np.float32(180.0)
    ori[ori >= 180.0] -= np.float32(180.0)
    bins = (ori * np.float32(cfg.bins / 180.0)).astype(np.int32)
    np.minimum(bins, cfg.bins - 1, out=bins)

    n_cr, n_cc = cfg.height // cfg.cell, cfg.width // cfg.cell
    h, w = n_cr * cfg.cell, n_cc * cfg.cell
    rows = (np.arange(h) // cfg.cell)[:, None]
    cols = (np.arange(w) // cfg.cell)[None, :]
    flat = ((rows * n_cc + cols) * cfg.bins + bins[:h, :w]).ravel()
    hist = np.bincount(flat, weights=mag[:h, :w].ravel(),
                       minlength=n_cr * n_cc * cfg.bins)
    hist = (hist / (cfg.cell * cfg.cell)).reshape(n_cr, n_cc, cfg.bins)

    b = cfg.block
    n_br, n_bc = n_cr - b + 1, n_cc - b + 1
    blocks = np.empty((n_br, n_bc, b, b, cfg.bins))
    for i in range(b):
        for j in range(b):
            blocks[:, :, i, j, :] = hist[i:i + n_br, j:j + n_bc, :]
    eps = 1e-5
    norm = np.sqrt((blocks ** 2).sum(axis=(2, 3, 4), keepdims=True) + eps ** 2)
    blocks = np.minimum(blocks / norm, 0.2)
    norm = np.sqrt((blocks ** 2).sum(axis=(2, 3, 4), keepdims=True) + eps ** 2)
    return (blocks / norm).astype(np.float32).ravel()


def _quantise_rows(x: np.ndarray) -> np.ndarray:
    """Non-negative rows -> int8 0..127, each row scaled by its own maximum (cosine-invariant)."""
    peak = x.max(axis=-1, keepdims=True)
    scale = np.where(peak > 0, 127.0 / np.where(peak > 0, peak, 1.0), 0.0)
    return np.rint(x * scale).astype(np.int8)


class HOGMatcher:
    """Cosine distance from one HOG descriptor to all N templates.

    ``storage='float32'`` is exact. ``storage='int8'`` (the default) quantises every row to
    0..127 with its own scale, which the cosine ignores, and multiplies with an int8 kernel:
    4x less memory traffic. The cosine of the quantised vectors differs from the float one by
    about 1e-3 (measured on Gardens Point, see the README).
    """

    name = 'hog'

    def __init__(self, templates: np.ndarray, storage: str = 'int8') -> None:
        import torch
        self._torch = torch
        self.storage = storage
        t = np.asarray(templates, dtype=np.float32)
        self.length = t.shape[1]
        if storage == 'int8':
            pad = (-self.length) % 8
            q = np.zeros((t.shape[0], self.length + pad), np.int8)
            q[:, :self.length] = _quantise_rows(t)
            norms = np.linalg.norm(q.astype(np.float64), axis=1)
            self._inv_norm = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
            self._t = torch.from_numpy(q)
            self._pad = pad
        else:
            norms = np.linalg.norm(t, axis=1, keepdims=True)
            self._t = np.ascontiguousarray(np.where(norms > 0, t / np.where(norms > 0, norms, 1),
                                                    0.0), dtype=np.float32)

    def reset(self) -> None:
        """HOG keeps no per-traverse state."""

    def distances(self, desc: np.ndarray) -> np.ndarray:
        """``desc``: ``(6156,)`` float32 -> ``(N,)`` float64 cosine distances (1 - cos)."""
        q = np.asarray(desc, dtype=np.float32)
        if self.storage == 'int8':
            qi = np.zeros((self.length + self._pad, 8), np.int8)
            qi[:self.length, 0] = _quantise_rows(q)
            qn = float(np.linalg.norm(qi[:, 0].astype(np.float64)))
            if qn == 0:
                return np.ones(self._t.shape[0])
            dots = self._torch._int_mm(self._t, self._torch.from_numpy(qi))[:, 0].numpy()
            return 1.0 - dots.astype(np.float64) * self._inv_norm / qn
        qn = float(np.linalg.norm(q))
        if qn == 0:
            return np.ones(self._t.shape[0])
        return 1.0 - (self._t @ (q / qn)).astype(np.float64)

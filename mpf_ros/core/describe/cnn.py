"""CNN and CNN-D: two descriptors from one convolutional feature map.

CNN: per channel 5 values, the global maximum and the maximum of each quadrant (quadrants
overlap on the middle row/column when a side is odd) -> ``(5 * C,)`` float32, ordered channel
major ``[c0: all, tl, tr, bl, br, c1: ...]``. Compared by cosine after standardisation
(paper section III-B; see ``CNNMatcher``).

CNN-D: per channel the (row, col) of the first maximum activation in row-major order ->
``(C, 2)`` int16. Distance: mean over channels of the Euclidean distance between the two
positions (paper eq. 1).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sparse

from mpf_ros.core.blas import one_blas_thread


def pooled_max(fmap: np.ndarray) -> np.ndarray:
    """``fmap``: ``(C, H, W)`` -> ``(5 * C,)`` float32 (global max + 4 quadrant maxima)."""
    _, h, w = fmap.shape
    h0, h1 = (h + 1) // 2, h // 2
    w0, w1 = (w + 1) // 2, w // 2
    out = np.stack([
        fmap.max(axis=(1, 2)),
        fmap[:, :h0, :w0].max(axis=(1, 2)),
        fmap[:, :h0, w1:].max(axis=(1, 2)),
        fmap[:, h1:, :w0].max(axis=(1, 2)),
        fmap[:, h1:, w1:].max(axis=(1, 2)),
    ], axis=1)
    return out.astype(np.float32).ravel()


def argmax_coordinates(fmap: np.ndarray) -> np.ndarray:
    """``fmap``: ``(C, H, W)`` -> ``(C, 2)`` int16 (row, col) of each channel's first maximum."""
    c, h, w = fmap.shape
    flat = fmap.reshape(c, h * w).argmax(axis=1)
    return np.stack([flat // w, flat % w], axis=1).astype(np.int16)


def _standardise(x: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    safe = np.where(std > 0, std, 1.0)
    return np.where(std > 0, (x - mean) / safe, 0.0)


def _unit_rows(x: np.ndarray) -> np.ndarray:
    """Each row over its L2 norm; a row of norm 0 (or NaN) is all zeros. One division into a
    new array, the rare bad rows zeroed in place (the map's passes at configure call it on
    every template)."""
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    ok = norm > 0
    out = x / np.where(ok, norm, 1.0)
    if not ok.all():
        out[~ok[..., 0]] = 0.0
    return out


class CNNMatcher:
    """Cosine distance between standardised pooled CNN descriptors.

    Standardisation as the authors' code does it (REFERENCE.md section 1): the reference map is
    z-scored per dimension over the whole reference traverse; each query frame is z-scored with
    the running mean and (population) standard deviation over all query frames so far, the
    current one included. A dimension with std 0 becomes 0, so the first query frame is all
    zeros: its distances are flat, which the normalisation treats as uninformative.
    """

    name = 'cnn'

    def __init__(self, templates, chunk: int = 8192, products: str = 'torch') -> None:
        """``templates``: ``(N, 5C)`` array, or stored descriptors read by ``chunks()``.
        ``products``: ``'torch'`` (torch.mv, in the CNN's own thread pool when the CNN runs on
        torch) or ``'onnxruntime'`` (NumPy on one BLAS thread: no torch in the process)."""
        if hasattr(templates, 'chunks') and templates.shape[0] * templates.shape[1] * 8 <= \
                64 * 2 ** 20:
            templates = templates.array()  # small enough: at once, bit for bit as before
        if not hasattr(templates, 'chunks'):
            ref = np.asarray(templates, dtype=np.float64)
            z = _standardise(ref, ref.mean(axis=0), ref.std(axis=0))
            self.templates = np.ascontiguousarray(_unit_rows(z), dtype=np.float32)
        else:  # two passes over the stored rows: statistics, then unit rows
            n, dim = templates.shape
            s1, s2 = np.zeros(dim), np.zeros(dim)
            for _, rows in templates.chunks(chunk):
                r = rows.astype(np.float64)
                s1 += r.sum(axis=0)
                s2 += (r * r).sum(axis=0)
            mean = s1 / max(n, 1)
            std = np.sqrt(np.maximum(s2 / max(n, 1) - mean * mean, 0.0))
            self.templates = np.empty((n, dim), np.float32)
            for s, rows in templates.chunks(chunk):
                self.templates[s:s + len(rows)] = _unit_rows(
                    _standardise(rows.astype(np.float64), mean, std))
        self.products = products
        if products == 'torch':
            # the product runs in torch, whose thread pool the CNN already uses: NumPy's BLAS
            # would start a second pool whose spinning threads slow the next CNN forward 3x
            import torch
            self._torch = torch
            self._t = torch.from_numpy(self.templates)
        elif products != 'onnxruntime':
            raise ValueError(f"products: expected 'torch' or 'onnxruntime', got {products!r}")
        self.reset()

    def reset(self) -> None:
        """Forget the running query statistics (call at the start of a new traverse)."""
        d = self.templates.shape[1]
        self._count = 0
        self._mean = np.zeros(d)
        self._m2 = np.zeros(d)

    def distances(self, desc: np.ndarray) -> np.ndarray:
        """``desc``: ``(5C,)`` raw pooled values -> ``(N,)`` float64 cosine distances."""
        x = np.asarray(desc, dtype=np.float64)
        self._count += 1
        delta = x - self._mean
        self._mean += delta / self._count
        self._m2 += delta * (x - self._mean)
        std = np.sqrt(np.maximum(self._m2, 0.0) / self._count)
        q = _unit_rows(_standardise(x, self._mean, std)).astype(np.float32)
        if self.products == 'torch':
            cos = self._torch.mv(self._t, self._torch.from_numpy(q)).numpy()
        else:
            with one_blas_thread():
                cos = self.templates @ q
        return 1.0 - cos.astype(np.float64)


class CNNDMatcher:
    """Mean Euclidean distance between per-channel argmax positions (paper eq. 1).

    Positions live on the ``H x W`` feature-map grid, so the distance of one channel is a
    lookup in an ``(HW, HW)`` table; the mean over channels is then one sparse product of the
    templates' one-hot position matrix ``(N, C * HW)`` with the query's looked-up rows. Exact.
    """

    name = 'cnnd'

    def __init__(self, templates: np.ndarray, grid: tuple[int, int]) -> None:
        pos = np.asarray(templates)  # int16 (or uint8): no int64 copy of the whole map
        n, c, _ = pos.shape
        h, w = grid
        self.grid = (h, w)
        self.channels = c
        rr, cc = np.divmod(np.arange(h * w), w)
        # float32 halves the memory traffic; the sum of C float32 terms is exact to ~1e-6.
        self._lut = (np.hypot(rr[:, None] - rr[None, :], cc[:, None] - cc[None, :]) / c
                     ).astype(np.float32)
        flat = (pos[:, :, 0].astype(np.int32) * w + pos[:, :, 1].astype(np.int32)) + \
            (np.arange(c, dtype=np.int32) * (h * w))[None, :]
        self._onehot = sparse.csr_matrix(
            (np.ones(n * c, np.float32), flat.ravel().astype(np.int32),
             np.arange(0, n * c + 1, c, dtype=np.int32)), shape=(n, c * h * w))

    def reset(self) -> None:
        """CNN-D keeps no per-traverse state."""

    def distances(self, desc: np.ndarray) -> np.ndarray:
        """``desc``: ``(C, 2)`` (row, col) positions -> ``(N,)`` float64 mean distances."""
        pos = np.asarray(desc, dtype=np.int64)
        h, w = self.grid
        rows = self._lut[pos[:, 0] * w + pos[:, 1]]
        return (self._onehot @ rows.ravel()).astype(np.float64)

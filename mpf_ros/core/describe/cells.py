"""The verification cells of an image: the dense CNN feature map of one block (stride 16: a
14 x 14 grid at the CNN's 224 x 224 input) as unit rows, one per cell, and a map's store of
them (``Cells``: int8 directions, projected onto the map's own leading directions).
``core/decide/verify.py`` matches them.

ROS-free; numpy only.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

def unit_cells(fmap: np.ndarray) -> np.ndarray:
    """``(C, h, w)`` feature map -> ``(h * w, C)`` float32 rows of unit L2 norm (row-major
    cells; a cell of norm 0 stays 0)."""
    c, h, w = fmap.shape
    x = np.asarray(fmap, np.float32).reshape(c, h * w).T
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return np.ascontiguousarray(x / np.where(n > 0, n, 1.0))



#: The MBConv block of EfficientNet-Lite0 whose output the cells are (stride 16: a 14 x 14 grid
#: at the CNN's 224 x 224 input, 112 channels), taken from the forward pass the CNN methods run
#: anyway (their block 12 comes after it).
CELLS_BLOCK = 9
#: The dimensions a map keeps of each cell: the leading principal directions of the map's own
#: cells (uncentred, so that a cell's direction, all the cosine needs, projects linearly),
#: each cell then stored as int8 (196 x 64 bytes = 12.5 KB a template). On Gardens Point day ->
#: night the separation of true from wrong templates is the same as with all 112 channels
#: (AUC .996 against .995), at 32 it drops (.985).
MAP_DIMS = 64
#: How many cells of the map the projection is fitted on, at most (a random sample).
FIT_CELLS = 200_000


def quantise_rows(x: np.ndarray) -> np.ndarray:
    """Rows (any leading shape, last axis the dimensions) as int8 codes of their direction:
    each row scaled to a largest magnitude of 127 (a row of zeros stays 0). Only directions are
    kept; the cosine between two cells needs nothing else."""
    x = np.asarray(x, np.float32)
    peak = np.abs(x).max(axis=-1, keepdims=True)
    return np.rint(x * (127.0 / np.where(peak > 0, peak, 1.0))).astype(np.int8)


def fit_basis(cells: np.ndarray, dims: int = MAP_DIMS, seed: int = 0) -> np.ndarray:
    """``(C, dims)`` float32 orthonormal columns: the leading eigenvectors of the second-moment
    matrix of unit ``cells`` (``(..., C)``), fitted on at most ``FIT_CELLS`` of them."""
    flat = np.asarray(cells, np.float32).reshape(-1, np.shape(cells)[-1])
    if len(flat) > FIT_CELLS:
        flat = flat[np.random.default_rng(seed).choice(len(flat), FIT_CELLS, replace=False)]
    flat = unit_rows(flat.astype(np.float64))
    w, v = np.linalg.eigh(flat.T @ flat)
    return np.ascontiguousarray(v[:, ::-1][:, :min(dims, flat.shape[1])], dtype=np.float32)


def unit_rows(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.where(n > 0, n, 1.0)


class Cells:
    """The verification cells of N images: ``codes`` ``(N, h * w, D)`` int8 directions over a
    ``grid`` of ``(h, w)`` cells, in the network's own ``channels`` when ``basis`` is None
    (a query traverse), else in the ``D`` columns of ``basis`` ``(channels, D)`` (a map).
    ``block`` names the network block they come from."""

    def __init__(self, codes: np.ndarray, grid: tuple[int, int], block: int,
                 basis: np.ndarray | None = None) -> None:
        codes = np.asarray(codes)
        if codes.ndim != 3 or codes.dtype != np.int8:
            raise ValueError(f'verification cells: expected (N, cells, dims) int8 codes, got '
                             f'{codes.shape} {codes.dtype}')
        h, w = (int(v) for v in grid)
        if codes.shape[1] != h * w:
            raise ValueError(f'verification cells: {codes.shape[1]} cells per image, but a '
                             f'{h} x {w} grid')
        if basis is not None:
            basis = np.asarray(basis, np.float32)
            if basis.ndim != 2 or basis.shape[1] != codes.shape[2]:
                raise ValueError(f'verification cells: a basis of shape {basis.shape} for '
                                 f'codes of {codes.shape[2]} dimensions')
        self.codes, self.grid, self.block, self.basis = codes, (h, w), int(block), basis

    def projected(self, dims: int = MAP_DIMS) -> 'Cells':
        """These cells (in all channels) onto the leading ``dims`` directions of their own
        (``fit_basis``): what a map stores. The same codes give the same projection, whether
        ``build-map`` or ``evaluate`` makes it."""
        if self.basis is not None:
            return self
        rows = unit_rows(np.asarray(self.codes, np.float32))
        basis = fit_basis(rows, dims)
        return Cells(quantise_rows(rows @ basis), self.grid, self.block, basis)

    @property
    def n(self) -> int:
        return int(self.codes.shape[0])

    @property
    def channels(self) -> int:
        """The network's channels (the basis's rows, or the codes' dimensions)."""
        return int(self.basis.shape[0]) if self.basis is not None else int(self.codes.shape[2])

    @property
    def nbytes_per_image(self) -> float:
        extra = 0 if self.basis is None else self.basis.nbytes / max(self.n, 1)
        return self.codes.shape[1] * self.codes.shape[2] + extra

    def subset(self, index) -> 'Cells':
        return Cells(np.ascontiguousarray(self.codes[index]), self.grid, self.block, self.basis)

    def replaced(self, rows: Mapping[int, np.ndarray]) -> 'Cells':
        """A copy with image ``t``'s cells replaced by ``rows[t]``, unit cells in the
        network's channels (``unit_cells`` of a new feature map)."""
        codes = np.array(self.codes)
        for t, cells in rows.items():
            codes[t] = quantise_rows(cells if self.basis is None else cells @ self.basis)
        return Cells(codes, self.grid, self.block, self.basis)

    def channel_rows(self, i: int) -> np.ndarray:
        """Image ``i``'s cells as unit rows in the network's channels (a map's projected cells
        are brought back through its basis: their direction within its span)."""
        x = np.asarray(self.codes[i], np.float32)
        if self.basis is not None:
            x = x @ self.basis.T
        return unit_rows(x).astype(np.float32)

    def check(self, n: int) -> None:
        if self.n != n:
            raise ValueError(f'verification cells: {self.n} images, the map has {n} templates')

"""Geometric verification of a match: do the query's and the template's dense CNN cells agree
on one image-to-image transform?

Each image is described by the cells of a convolutional feature map (``(h * w, C)`` rows, each
L2-normalised). Two images are compared by matching their cells by mutual nearest neighbour
of the cosine, and counting the matches that one homography between the two cell grids
explains (RANSAC, OpenCV). A true place shares a scene seen through one camera motion, so its
cells agree on one transform; a wrong place's mutual neighbours are scattered. The count is
independent evidence beside the four whole-image descriptors: it looks at where the parts of
the image are, not at how alike the whole images are.

ROS-free; numpy and OpenCV only.
"""

from __future__ import annotations

import collections
import functools
from typing import Mapping, Sequence

import cv2
import numpy as np


def unit_cells(fmap: np.ndarray) -> np.ndarray:
    """``(C, h, w)`` feature map -> ``(h * w, C)`` float32 rows of unit L2 norm (row-major
    cells; a cell of norm 0 stays 0)."""
    c, h, w = fmap.shape
    x = np.asarray(fmap, np.float32).reshape(c, h * w).T
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return np.ascontiguousarray(x / np.where(n > 0, n, 1.0))


@functools.lru_cache(maxsize=8)
def cell_centres(grid: tuple[int, int]) -> np.ndarray:
    """``(h * w, 2)`` float32 (x, y) of each cell's centre, in cells, row-major (one
    read-only array per grid)."""
    h, w = (int(v) for v in grid)
    ys, xs = np.mgrid[0:h, 0:w]
    pts = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1).astype(np.float32)
    pts.flags.writeable = False
    return pts


def inliers_many(a: np.ndarray, bs: np.ndarray, grid: tuple[int, int],
                 threshold: float = 1.0, model: str = 'similarity') -> list[int]:
    """``inliers(a, b)`` for every ``b`` of ``bs`` ``(K, cells, D)``, the similarities of
    all K in one matrix product."""
    k, nb, _ = bs.shape
    if k == 0:
        return []
    sim = (a @ bs.reshape(k * nb, -1).T).reshape(len(a), k, nb)
    ab = sim.argmax(axis=2)                      # (na, K): a's best cell of each b
    ba = sim.argmax(axis=0)                      # (K, nb): each b's best cell of a
    rows = np.arange(len(a))
    pts = cell_centres(tuple(grid))
    out = []
    for j in range(k):
        i = np.flatnonzero(ba[j][ab[:, j]] == rows)
        out.append(_consensus(pts, i, ab[i, j], grid, threshold, model))
    return out


def _consensus(pts: np.ndarray, i: np.ndarray, j: np.ndarray, grid, threshold: float,
               model: str) -> int:
    if model == 'translation':
        return translation_votes(i, j, grid, threshold)
    if len(i) < 4:
        return 0
    src, dst = pts[i], pts[j]
    if model == 'homography':
        _, mask = cv2.findHomography(src, dst, cv2.RANSAC, threshold, maxIters=500,
                                     confidence=0.995)
    elif model == 'similarity':
        _, mask = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC,
                                              ransacReprojThreshold=threshold, maxIters=500,
                                              confidence=0.995)
    else:
        raise ValueError(f"model: expected 'homography', 'similarity' or 'translation', "
                         f'got {model!r}')
    return 0 if mask is None else int(mask.sum())


def inliers(a: np.ndarray, b: np.ndarray, grid: tuple[int, int],
            threshold: float = 1.0, model: str = 'homography') -> int:
    """How many mutual nearest-neighbour cell matches between ``a`` and ``b`` (unit rows over
    the same ``grid``) one transform explains to within ``threshold`` cells: a homography
    (``model='homography'``) or a similarity (``'similarity'``: rotation, scale and
    shift)."""
    return inliers_many(a, np.asarray(b)[None], grid, threshold, model)[0]


def translation_votes(i: np.ndarray, j: np.ndarray, grid: tuple[int, int],
                      radius: float = 1.0) -> int:
    """The most matches ``i -> j`` (row-major cell indices over ``grid``) that one shift of
    the grid explains to within ``radius`` cells in x and y: every match votes for its own
    shift, and the best shift's votes within the +-``radius`` box are counted (an exhaustive
    consensus, deterministic, no sampling)."""
    if len(i) == 0:
        return 0
    h, w = grid
    dy = j // w - i // w
    dx = j % w - i % w
    r = int(np.floor(radius))
    votes = np.zeros((2 * h + 2 * r + 1, 2 * w + 2 * r + 1), np.int32)
    np.add.at(votes, (dy + h + r, dx + w + r), 1)
    if r:  # the box sum around every shift: cumulative sums over both axes
        c = np.pad(votes.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
        k = 2 * r + 1
        votes = c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]
    return int(votes.max())


# --- the verification data of a map and of a query traverse --------------------------------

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
    flat = _unit(flat.astype(np.float64))
    w, v = np.linalg.eigh(flat.T @ flat)
    return np.ascontiguousarray(v[:, ::-1][:, :min(dims, flat.shape[1])], dtype=np.float32)


def _unit(x: np.ndarray) -> np.ndarray:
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
        rows = _unit(np.asarray(self.codes, np.float32))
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
        return _unit(x).astype(np.float32)

    def check(self, n: int) -> None:
        if self.n != n:
            raise ValueError(f'verification cells: {self.n} images, the map has {n} templates')


# --- verifying the engine's matches as a traverse goes on ----------------------------------

#: Frames of the matched path whose inliers are summed: a single frame's count cannot tell the
#: true template from its neighbours, the last few frames along the path can (the filer's
#: prototype: 5 frames, shifts of -4..+4).
FRAMES = 5
#: The path is verified at shifts of up to this many templates, and reported at the best one.
SHIFT = 4
#: Decoys: the same path moved by these fractions of the map, far from every true place. The
#: decoy sums seen on this traverse are the route's own measure of what a wrong place scores
#: with this camera, in this light, against this map: their ``DECOY_QUANTILE`` is the bar.
DECOYS = (0.2, 0.4, 0.6, 0.8)
#: The quantile of the recent decoy sums (the last ``DECOY_MEMORY``, a thousand frames'
#: worth) that a verified match must beat ``MARGIN`` times. Their maximum instead (measured)
#: lets one decoy that happens to land on a look-alike stretch raise the bar for the rest of
#: the route: Gardens Point's shifted runs then verified almost nothing (mean recall of
#: accepted .58 against .78, the same precision).
DECOY_QUANTILE = 0.99
DECOY_MEMORY = 4000
#: A verified match sums at least this many times the decoys' quantile ...
MARGIN = 2.0
#: ... and at least this many times the best shift more than ``PEAK_RADIUS`` templates from
#: its own: one place, singled out at the ground truth's resolution, not a stretch of alike
#: views (a corridor).
PEAK = 1.1
PEAK_RADIUS = 2
#: Decoy sums seen before any match may be verified (10 frames' worth).
MIN_DECOYS = 40
#: The newest frame's own inliers must agree with the window's shift: within this many
#: templates of it (the robust preset's confidence radius) they are at least as many as at
#: every shift more than ``PEAK_RADIUS`` away. The window's sum assumes the path is off by
#: the same shift over all its frames; where the robot changed speed, the path lags (or
#: runs ahead) at its newest frames, the sum still peaks where the older frames put it, and
#: the report would be confirmed templates off (measured: the 15 wrong verified acceptances
#: of Gardens Point's speed profiles and the 2 of its one constant-speed run below .99;
#: docs/verification.md).
AGREE_RADIUS = 1
#: RANSAC model and threshold (cells) of ``inliers``.
MODEL, THRESHOLD = 'similarity', 1.0


_BLAS = None


def _one_blas_thread():
    """A context in which numpy's BLAS runs on one thread (``threadpoolctl``)."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api='blas')


class Verdict:
    """What verification said of one frame: ``shift`` (templates the reported match moved:
    the path's best aligned offset), ``verified``, ``score`` (the path's inlier sum at that
    shift), ``decoy`` (the decoys' quantile so far; inf before ``MIN_DECOYS``) and ``ratio``
    (``score / decoy``; 0 before)."""

    __slots__ = ('shift', 'verified', 'score', 'decoy', 'ratio')

    def __init__(self, shift: int, verified: bool, score: float, decoy: float) -> None:
        self.shift, self.verified, self.score, self.decoy = shift, verified, score, decoy
        self.ratio = score / decoy if np.isfinite(decoy) and decoy > 0 else 0.0


class Verifier:
    """Geometric verification of the engine's path against a map's ``Cells``.

    Each frame: the query's cells against the templates along the last ``FRAMES`` frames of
    the matched path, shifted by ``-SHIFT..SHIFT``, and against ``DECOYS`` (the path moved far
    away). A match is verified when the best shift's inlier sum is at least ``MARGIN`` times
    the ``DECOY_QUANTILE`` of the decoy sums seen on this traverse and ``PEAK`` times every
    shift more than ``PEAK_RADIUS`` from it, over a window in which the path moved (a path
    standing still repeats one view, whose inliers cannot place it among its neighbours),
    and the newest frame's own inliers agree with that shift (``AGREE_RADIUS``); it is then
    reported at that shift, unless the engine accepted it itself. Work per frame: about
    ``2 * SHIFT + 1 + len(DECOYS)`` cell matchings (the older frames' are kept), never the
    whole map."""

    def __init__(self, cells: Cells) -> None:
        if cells.basis is None:
            raise ValueError('a map\'s verification cells need their basis (build-map '
                             'stores one)')
        self.cells = cells
        self.n = cells.n
        self._templates: dict[int, np.ndarray] = {}
        self.reset()

    def reset(self) -> None:
        self._frames: dict[int, np.ndarray] = {}
        self._pairs: dict[tuple[int, int], int] = {}
        self._decoys: collections.deque = collections.deque(maxlen=DECOY_MEMORY)
        self._t = -1

    def project(self, cells: np.ndarray) -> np.ndarray:
        """Query cells (unit rows in the network's channels) -> unit rows in the map's
        basis."""
        return _unit(np.asarray(cells, np.float32) @ self.cells.basis).astype(np.float32)

    def _template(self, k: int) -> np.ndarray:
        row = self._templates.get(k)
        if row is None:
            row = _unit(np.asarray(self.cells.codes[k], np.float32)).astype(np.float32)
            if len(self._templates) > 4096:
                self._templates.clear()
            self._templates[k] = row
        return row

    def _pairs_of(self, path: Sequence[int], offset: int, wrap: bool) -> list[tuple[int, int]]:
        """The (frame, template) pairs of the path's last frames moved by ``offset``."""
        out = []
        for i in range(min(FRAMES, len(path), self._t + 1)):
            k = int(path[-1 - i]) + offset
            if wrap:
                k %= self.n
            elif not 0 <= k < self.n:
                continue
            out.append((self._t - i, k))
        return out

    def _fill(self, pairs: Sequence[tuple[int, int]]) -> None:
        """Count the inliers of every pair not yet counted, each frame's in one product."""
        todo: dict[int, list[int]] = {}
        for t, k in pairs:
            if (t, k) not in self._pairs:
                todo.setdefault(t, []).append(k)
        for t, ks in todo.items():
            ks = sorted(set(ks))
            counts = inliers_many(self._frames[t], np.stack([self._template(k) for k in ks]),
                                  self.cells.grid, THRESHOLD, MODEL)
            self._pairs.update({(t, k): c for k, c in zip(ks, counts)})

    def step(self, cells: np.ndarray | None, path: Sequence[int]) -> Verdict | None:
        """One frame: its cells (unit rows in the network's channels; None: no cells, the
        frame is not verified and the window restarts) and the engine's path over the frames
        so far (oldest first, the newest frame's template last; empty: not localized).

        Its matrix products are small (196 x 64 by 64 x 2 548 at most): run on one BLAS
        thread. On more, the BLAS pool's threads spin on after each product and slowed the
        CNN's next forward pass to 2.5 times its time (bench, robust, N = 4000: extraction
        64 ms beside verification against 25 ms without it)."""
        with _one_blas_thread():
            return self._step(cells, path)

    def _step(self, cells: np.ndarray | None, path: Sequence[int]) -> Verdict | None:
        if cells is None:
            self.reset()
            return None
        self._t += 1
        t = self._t
        self._frames[t] = self.project(cells)
        for old in [f for f in self._frames if f <= t - FRAMES]:
            del self._frames[old]
        if len(self._pairs) > 64 * FRAMES * (2 * SHIFT + 1 + len(DECOYS)):
            self._pairs = {k: v for k, v in self._pairs.items() if k[0] > t - FRAMES}
        if len(path) == 0 or self.n < 2:
            return None
        shifts = [self._pairs_of(path, s, False) for s in range(-SHIFT, SHIFT + 1)]
        # decoys exist only on a map longer than the shift window
        decoys = [self._pairs_of(path, int(round(self.n * f)), True) for f in DECOYS] \
            if self.n > 2 * SHIFT + 1 else []
        self._fill([p for group in shifts + decoys for p in group])
        sums = np.array([sum(self._pairs[p] for p in group) for group in shifts], np.float64)
        for group in decoys:
            self._decoys.append(sum(self._pairs[p] for p in group))
        best = int(np.argmax(sums - 1e-6 * np.abs(np.arange(-SHIFT, SHIFT + 1))))
        score = float(sums[best])
        far = np.abs(np.arange(len(sums)) - best) > PEAK_RADIUS
        other = float(sums[far].max()) if far.any() else 0.0
        decoy = float(np.quantile(np.fromiter(self._decoys, float), DECOY_QUANTILE)) \
            if len(self._decoys) >= MIN_DECOYS else float('inf')
        # a path that stood still over the window repeats one view: no alignment evidence
        window = path[-min(FRAMES, len(path), t + 1):]
        moved = window[0] != window[-1]
        verified = bool(moved and score > MARGIN * decoy and score > PEAK * max(other, 1.0))
        if verified and far.any():  # ... and the newest frame agrees (AGREE_RADIUS)
            own = np.array([self._pairs.get((t, int(path[-1]) + s), -1)
                            for s in range(-SHIFT, SHIFT + 1)], np.float64)
            near = np.abs(np.arange(len(sums)) - best) <= AGREE_RADIUS
            verified = bool(own[near].max() >= own[far].max())
        return Verdict(best - SHIFT, verified, score, decoy)

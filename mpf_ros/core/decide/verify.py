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
from typing import Sequence

import cv2
import numpy as np

from mpf_ros.core.blas import one_blas_thread
from mpf_ros.core.describe.cells import Cells, unit_rows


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
#: Sixteen fractions (0.2 .. 0.8) instead of four were measured: the same recall of accepted
#: once verification waits as long (Gardens Point day -> night .900 against .905, ramp .843
#: both), verdicts on the same paths as stable when a stretch of the map is taken out
#: (``python -m experiments.map_subset``), at 3 ms a frame more: not kept.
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
#: Decoy sums seen before any match may be verified: 10 frames' worth (the engine's own
#: acceptance waits as long, ``accept_min_evidence``: over a traverse's first frames a wrong
#: place can match them all).
MIN_DECOYS = 10 * len(DECOYS)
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

    def __init__(self, cells: Cells, segments=None) -> None:
        """``segments`` (``core/map/segments.py``): a path's template is compared with the
        shifts of it that stay in its own segment only."""
        if cells.basis is None:
            raise ValueError('a map\'s verification cells need their basis (build-map '
                             'stores one)')
        self.cells = cells
        self.n = cells.n
        self.segments = None if segments is None or segments.single else segments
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
        return unit_rows(np.asarray(cells, np.float32) @ self.cells.basis).astype(np.float32)

    def _template(self, k: int) -> np.ndarray:
        row = self._templates.get(k)
        if row is None:
            row = unit_rows(np.asarray(self.cells.codes[k], np.float32)).astype(np.float32)
            if len(self._templates) > 4096:
                self._templates.clear()
            self._templates[k] = row
        return row

    def _pairs_of(self, path: Sequence[int], offset: int, wrap: bool) -> list[tuple[int, int]]:
        """The (frame, template) pairs of the path's last frames moved by ``offset``."""
        out = []
        seg = self.segments
        for i in range(min(FRAMES, len(path), self._t + 1)):
            at = int(path[-1 - i])
            k = at + offset
            if wrap:
                k %= self.n
            elif not 0 <= k < self.n or (seg is not None and seg.first[k] != seg.first[at]):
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
        with one_blas_thread():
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
        if self.segments is not None:  # a shift that moves the match out of its segment
            first = self.segments.first
            k = int(path[-1])
            for i, s in enumerate(range(-SHIFT, SHIFT + 1)):
                if not 0 <= k + s < self.n or first[k + s] != first[k]:
                    sums[i] = -np.inf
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

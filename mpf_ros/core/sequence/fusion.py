"""Multi-Process Fusion: which methods a frame's emission uses (paper section III-E).

Each rule takes the methods' normalised observations of one frame, ``obs`` ``(M, N)`` in the
order of ``methods``, and returns a keep mask ``(M,)`` bool (soft weights for ``weighted``).
Rules need at least three methods to single one out; with fewer every method is kept.
``index`` (optional, ``(N,)``): the template index of each column, where the columns are a
subset of the map (the fast path's active set); the rules' "best index" and "+-R" are then in
templates, not in columns. Without it column ``k`` is template ``k``.
"""

from __future__ import annotations

import numpy as np

from mpf_ros.core.config import CODE_RULE_PRIORITY
from mpf_ros.core.sequence.hmm import column_quality, max_outside_among


def _templates(columns: np.ndarray, index: np.ndarray | None) -> np.ndarray:
    return columns if index is None else index[columns].astype(np.int64)


def keep_all(obs: np.ndarray, methods: tuple[str, ...], r_window: int,
             index: np.ndarray | None = None) -> np.ndarray:
    return np.ones(obs.shape[0], dtype=bool)


def drop_furthest_from_mean(obs: np.ndarray, methods: tuple[str, ...], r_window: int,
                            index: np.ndarray | None = None) -> np.ndarray:
    """Paper rule (and code until Sept 2018): each method's best template index; the method
    whose index is furthest from the mean of those indices is dropped (first one on ties)."""
    keep = np.ones(obs.shape[0], dtype=bool)
    if obs.shape[0] < 3:
        return keep
    best = _templates(obs.argmax(axis=1), index).astype(np.float64)
    keep[int(np.argmax(np.abs(best - best.mean())))] = False
    return keep


def vote_within_window(obs: np.ndarray, methods: tuple[str, ...], r_window: int,
                       index: np.ndarray | None = None) -> np.ndarray:
    """The authors' code after Dec 2018: a method scores a point for every other method whose
    best index lies within +-R of its own. All scores 0 or all M-1: keep all. Otherwise the top
    scorer wins (ties broken in the order CNN, CNN-D, HOG, SAD) and, of the others, the one with
    the lowest observation at the winner's best index is dropped."""
    m = obs.shape[0]
    keep = np.ones(m, dtype=bool)
    if m < 3:
        return keep
    best_col = obs.argmax(axis=1)
    best = _templates(best_col, index)
    close = np.abs(best[:, None] - best[None, :]) <= r_window
    scores = close.sum(axis=1) - 1
    if np.all(scores == 0) or np.all(scores == m - 1):
        return keep
    top = scores.max()
    order = [methods.index(p) for p in CODE_RULE_PRIORITY if p in methods]
    winner = next(i for i in order if scores[i] == top)
    others = [i for i in range(m) if i != winner]
    at_winner = obs[others, best_col[winner]]
    keep[others[int(np.argmin(at_winner))]] = False
    return keep


def distinctiveness_weights(obs: np.ndarray, methods: tuple[str, ...], r_window: int,
                            index: np.ndarray | None = None) -> np.ndarray:
    """Soft fusion (beyond the paper): each method is weighted by how distinctive its own
    single-frame peak is, ``w_m = 1 - Q_m`` with ``Q_m`` the quality ratio of ``log O_m``
    (max over the largest value outside +-R; 1 = no distinct peak). The weights are scaled to
    sum to the number of methods, so the emission keeps the scale of the plain sum. Returns
    float weights ``(M,)``."""
    logs = np.log(obs)
    w = np.array([max(0.0, 1.0 - (column_quality(row, r_window) if index is None else
                                  _quality_among(row, index, r_window))) for row in logs])
    if w.sum() <= 0:
        return np.ones(obs.shape[0])
    return w * (obs.shape[0] / w.sum())


def _quality_among(row: np.ndarray, index: np.ndarray, r_window: int) -> float:
    """``hmm.column_quality`` of a column held over the templates ``index`` only."""
    pos = int(np.argmax(row))
    outside = max_outside_among(row, index, int(index[pos]), r_window)
    if not np.isfinite(outside) or outside == 0.0:
        return 1.0
    return float(row[pos] / outside)


RULES = {
    'weighted': distinctiveness_weights,
    'none': keep_all,
    'mpf': drop_furthest_from_mean,
    'mpf-code': vote_within_window,
}

"""Ground truth and precision-recall metrics (REFERENCE.md section 5).

Conventions, for a quality threshold t (a query is *accepted* when its quality <= t):

* ``standard`` (default, usual VPR practice): precision = correct accepted / accepted;
  recall = correct accepted / queries that have a true match.
* ``code`` (the authors' MATLAB): an accepted wrong match is a false positive only; a query is
  a false negative only when it is rejected: recall = TP / (TP + rejected queries with a match).

Queries without a match (before S_min frames) are never accepted and never correct.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from mpf_ros.core.errors import MPFError


class GroundTruth:
    """For each query index the set of reference indices that count as correct."""

    def __init__(self, sets: Sequence[frozenset[int]]) -> None:
        self.sets = list(sets)

    def __len__(self) -> int:
        return len(self.sets)

    def correct(self, query: int, template: int) -> bool:
        return 0 <= query < len(self.sets) and template in self.sets[query]

    def has_match(self, query: int) -> bool:
        return 0 <= query < len(self.sets) and bool(self.sets[query])

    @classmethod
    def from_csv(cls, path: Path, n_queries: int | None = None) -> 'GroundTruth':
        """``query_index,reference_indices`` (space separated) -- the ``../shared/data`` form."""
        sets: dict[int, frozenset[int]] = {}
        with open(path, newline='') as f:
            reader = csv.reader(f)
            head = next(reader, None)
            if head is None or [h.strip() for h in head[:2]] != ['query_index',
                                                                   'reference_indices']:
                raise MPFError(f'{path}: expected header query_index,reference_indices, got '
                               f'{head}')
            for line, row in enumerate(reader, start=2):
                if not row:
                    continue
                try:
                    refs = row[1].split() if len(row) > 1 else []
                    sets[int(row[0])] = frozenset(int(r) for r in refs)
                except ValueError as err:
                    raise MPFError(f'{path}:{line}: cannot parse {row}') from err
        n = max(sets) + 1 if sets else 0
        if n_queries is not None:
            n = max(n, n_queries)
        return cls([sets.get(i, frozenset()) for i in range(n)])

    @classmethod
    def from_tolerance(cls, n_queries: int, n_refs: int, tolerance: int) -> 'GroundTruth':
        """Frame-aligned traverses: query i matches references i - tol .. i + tol."""
        return cls([frozenset(range(max(0, i - tolerance), min(n_refs, i + tolerance + 1)))
                    for i in range(n_queries)])

    @classmethod
    def from_positions(cls, ref_xy: np.ndarray, query_xy: np.ndarray, radius: float,
                       kind: str = 'xy') -> 'GroundTruth':
        """Every reference within ``radius`` metres of the query position."""
        ref_xy = np.asarray(ref_xy, float)
        query_xy = np.asarray(query_xy, float)
        if kind == 'latlon':
            lat0 = math.radians(float(np.nanmean(ref_xy[:, 0])))
            scale = np.array([111_320.0, 111_320.0 * math.cos(lat0)])
            ref_xy, query_xy = ref_xy * scale, query_xy * scale
        sets = []
        for q in query_xy:
            d = np.hypot(*(ref_xy - q).T)
            sets.append(frozenset(int(i) for i in np.flatnonzero(d <= radius)))
        return cls(sets)


def read_positions_csv(path: Path) -> tuple[np.ndarray, str]:
    """A CSV with ``x,y`` (metres) or ``lat,lon`` columns, one row per frame."""
    with open(path, newline='') as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise MPFError(f'{path}: no rows')
    cols = {c.strip().lower(): c for c in rows[0]}
    for kind, (a, b) in (('xy', ('x', 'y')), ('latlon', ('lat', 'lon'))):
        if a in cols and b in cols:
            return np.array([[float(r[cols[a]]), float(r[cols[b]])] for r in rows]), kind
    raise MPFError(f'{path}: expected columns x,y or lat,lon, found {list(cols)}')


def pr_curve(quality: np.ndarray, correct: np.ndarray, has_match: np.ndarray,
             convention: str = 'standard') -> dict[str, np.ndarray]:
    """Precision and recall at every distinct threshold (all accepted up to that quality).

    Arguments are ``(n_queries,)``; ``quality`` is NaN for a query with no match output.
    Returns arrays ``thresholds``, ``precision``, ``recall`` (ascending thresholds).
    """
    quality = np.asarray(quality, float)
    valid = np.isfinite(quality)
    order = np.argsort(quality[valid], kind='stable')
    q = quality[valid][order]
    c = np.asarray(correct, bool)[valid][order]
    tp = np.cumsum(c)
    fp = np.cumsum(~c)
    last = np.r_[q[1:] != q[:-1], True] if q.size else np.zeros(0, bool)
    tp, fp, q = tp[last], fp[last], q[last]
    n_pos = int(np.asarray(has_match, bool).sum())
    precision = tp / np.maximum(tp + fp, 1)
    if convention == 'code':
        with_match = np.asarray(has_match, bool)
        rejected_with_match = np.array([
            int((with_match & ~(np.nan_to_num(quality, nan=np.inf) <= t)).sum()) for t in q])
        recall = tp / np.maximum(tp + rejected_with_match, 1)
    elif convention == 'standard':
        recall = tp / max(n_pos, 1)
    else:
        raise MPFError(f"recall convention: expected 'standard' or 'code', got {convention!r}")
    return {'thresholds': q, 'precision': precision, 'recall': recall}


def summarise(templates: Sequence[int], quality: Sequence[float], gt: GroundTruth,
              convention: str = 'standard') -> dict[str, float | list]:
    """R@1, AUC, max F1, recall at 100 % precision and the PR points of one run."""
    n = len(templates)
    correct = np.array([gt.correct(i, int(t)) for i, t in enumerate(templates)])
    has_match = np.array([gt.has_match(i) for i in range(n)])
    curve = pr_curve(np.asarray(quality, float), correct, has_match, convention)
    p, r = curve['precision'], curve['recall']
    f1 = np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)
    perfect = r[p >= 1.0]
    # Area under the PR curve as a step integral (average precision): sum of dR * P.
    auc = float(np.sum(np.diff(np.r_[0.0, r]) * p)) if r.size else 0.0
    return {
        'n_queries': n,
        'n_with_match': int(has_match.sum()),
        'recall_at_1': float(correct.sum() / max(has_match.sum(), 1)),
        'recall_at_100p': float(perfect.max()) if perfect.size else 0.0,
        'max_f1': float(f1.max()) if f1.size else 0.0,
        'auc': auc,
        'recall_convention': convention,
        'pr_points': [{'threshold': float(t), 'precision': float(pp), 'recall': float(rr)}
                      for t, pp, rr in zip(curve['thresholds'], p, r)],
    }


def precision_text(precision: float | None, n_accepted: int, digits: int = 3) -> str:
    """The precision of ``accepted`` for a table or a log line: undefined where nothing was
    accepted (``precision`` None or NaN), so written as such, with the count."""
    if precision is None or n_accepted == 0 or not math.isfinite(float(precision)):
        return f'null ({n_accepted} accepted)'
    return f'{float(precision):.{digits}f}'


def true_place(gt: GroundTruth, query: int) -> int | None:
    """The template a query was taken at: the middle of its ground-truth set (which holds
    the true place and the tolerance either side of it); None without a match."""
    if not gt.has_match(query):
        return None
    s = sorted(gt.sets[query])
    return s[len(s) // 2]


def interval_coverage(intervals: Sequence[tuple[int, int] | None], gt: GroundTruth,
                      level: float) -> dict:
    """How often the published intervals ``[low, high]`` (None: not localized) hold the true
    place (``true_place``), against the ``level`` they claim: the calibration of the
    along-route uncertainty. Over the queries that have an interval and a true match;
    ``interval_coverage`` None when there are none."""
    held, widths = [], []
    for i, iv in enumerate(intervals):
        t = true_place(gt, i)
        if iv is None or t is None:
            continue
        lo, hi = iv
        held.append(lo <= t <= hi)
        widths.append(hi - lo + 1)
    return {'interval_level': float(level),
            'interval_coverage': float(np.mean(held)) if held else None,
            'n_intervals': len(held),
            'interval_median_width': float(np.median(widths)) if widths else None}

"""Poses of a reference traverse: interpolation at image stamps, keyframes, and the covariance of
a match's pose. No ROS imports: the bag readers hand in plain arrays.

* ``PoseTrack``: a pose stream (stamps, x/y or lat/lon, optional yaw, frame id).
* ``interpolate``: each image's pose at its stamp, position linearly and yaw along the shortest
  arc; an image outside the stream's time span or between two poses further apart in time than
  ``max_gap`` gets no pose (never an extrapolated one) and is counted by reason.
* ``keyframes_by_distance`` / ``KeyframeByChange``: which frames a map keeps.
* ``interval_covariance``: the 6x6 covariance published with ``/mpf/pose``, from the match's
  interval of templates; ``pose_covariance`` where a match has none (SeqSLAM).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from mpf_ros.core.errors import MPFError

EARTH_RADIUS_M = 6_371_000.0


class PoseError(MPFError):
    """A pose stream is missing, of the wrong type or unusable."""


@dataclass
class PoseTrack:
    stamps: np.ndarray           # (M,) seconds, increasing
    position: np.ndarray         # (M, 2): x, y in metres, or lat, lon in degrees
    yaw: np.ndarray | None       # (M,) radians, or None (NavSatFix)
    kind: str                    # 'xy' or 'latlon'
    frame_id: str = ''
    source_type: str = ''
    dropped: int = 0             # samples dropped as unusable (NaN, no fix, repeated stamps)

    @classmethod
    def from_samples(cls, stamps, position, yaw, kind: str, frame_id: str = '',
                     source_type: str = '') -> 'PoseTrack':
        """Validated, sorted by stamp; samples with a NaN/inf value or a repeated stamp are
        dropped and counted. Raises ``PoseError`` when nothing usable is left."""
        t = np.asarray(stamps, float).reshape(-1)
        p = np.asarray(position, float).reshape(-1, 2)
        y = None if yaw is None else np.asarray(yaw, float).reshape(-1)
        if len(p) != len(t) or (y is not None and len(y) != len(t)):
            raise PoseError(f'{len(t)} pose stamps but {len(p)} positions')
        ok = np.isfinite(t) & np.isfinite(p).all(axis=1) & (t > 0)
        if y is not None:
            ok &= np.isfinite(y)
        if kind == 'latlon':
            ok &= (np.abs(p[:, 0]) <= 90) & (np.abs(p[:, 1]) <= 180)
        n_in = len(t)
        order = np.argsort(t[ok], kind='stable')
        t, p = t[ok][order], p[ok][order]
        y = None if y is None else y[ok][order]
        if len(t) > 1:
            first = np.concatenate([[True], np.diff(t) > 0])
            t, p = t[first], p[first]
            y = None if y is None else y[first]
        if len(t) < 2:
            raise PoseError(f'the pose stream has {len(t)} usable sample(s) of {n_in} '
                            '(NaN or infinite values, zero stamps or no fix dropped): expected '
                            'at least 2 to interpolate between')
        return cls(t, p, y, kind, frame_id, source_type, dropped=n_in - len(t))


def wrap_angle(a):
    """Angles to (-pi, pi]."""
    return -((-np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi)


def interpolate(track: PoseTrack, stamps, max_gap: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Counter]:
    """Poses at ``stamps``: ``(position (N, 2), yaw (N,), ok (N,) bool, reasons)``. Rows with
    ``ok`` False are NaN; ``reasons`` counts them by cause ('before the pose stream', 'after
    the pose stream', 'in a pose gap', 'no stamp')."""
    s = np.asarray(stamps, float).reshape(-1)
    n = len(s)
    pos = np.full((n, 2), np.nan)
    yaw = np.full(n, np.nan)
    ok = np.zeros(n, bool)
    reasons: Counter = Counter()
    t = track.stamps
    for k in range(n):
        sk = s[k]
        if not np.isfinite(sk) or sk <= 0:
            reasons['no stamp'] += 1
            continue
        if sk < t[0]:
            reasons['before the pose stream'] += 1
            continue
        if sk > t[-1]:
            reasons['after the pose stream'] += 1
            continue
        i = int(np.searchsorted(t, sk, side='right')) - 1  # t[i] <= sk < t[i + 1]
        if sk == t[i] or i == len(t) - 1:  # a pose sample at exactly this stamp
            pos[k] = track.position[i]
            if track.yaw is not None:
                yaw[k] = track.yaw[i]
        else:
            if t[i + 1] - t[i] > max_gap:
                reasons['in a pose gap'] += 1
                continue
            a = (sk - t[i]) / (t[i + 1] - t[i])
            pos[k] = track.position[i] + a * (track.position[i + 1] - track.position[i])
            if track.yaw is not None:
                d = float(wrap_angle(track.yaw[i + 1] - track.yaw[i]))
                yaw[k] = float(wrap_angle(track.yaw[i] + a * d))
        ok[k] = True
    return pos, yaw, ok, reasons


def metric_steps(position: np.ndarray, kind: str) -> np.ndarray:
    """Distance in metres between consecutive rows of ``position`` (``(N-1,)``)."""
    p = np.asarray(position, float)
    if len(p) < 2:
        return np.zeros(0)
    if kind == 'latlon':
        lat = np.radians(p[:, 0])
        dlat = np.diff(lat)
        dlon = np.radians(np.diff(p[:, 1]))
        a = np.sin(dlat / 2) ** 2 + np.cos(lat[:-1]) * np.cos(lat[1:]) * np.sin(dlon / 2) ** 2
        return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0, 1)))
    return np.hypot(*np.diff(p, axis=0).T)


def distance(a, b, kind: str) -> float:
    return float(metric_steps(np.stack([np.asarray(a, float), np.asarray(b, float)]), kind)[0])


def keyframes_by_distance(position: np.ndarray, kind: str, min_spacing: float) -> np.ndarray:
    """Indices kept when a frame is kept only once the robot moved ``min_spacing`` metres from
    the last kept one (the first frame is always kept)."""
    if min_spacing < 0 or not math.isfinite(min_spacing):
        raise MPFError(f'--min-spacing: expected metres >= 0, got {min_spacing}')
    keep = [0] if len(position) else []
    for i in range(1, len(position)):
        if distance(position[keep[-1]], position[i], kind) >= min_spacing:
            keep.append(i)
    return np.asarray(keep, int)


class KeyframeByChange:
    """Keeps a frame only when it differs from the last kept one by at least ``min_change``:
    the mean absolute difference of their 64x32 patch-normalised greyscale thumbnails (the SAD
    descriptor, in grey levels 0-255; patch normalisation makes it insensitive to brightness,
    so a robot standing still under changing light still counts as standing still)."""

    def __init__(self, min_change: float) -> None:
        if not 0 <= min_change <= 255 or not math.isfinite(min_change):
            raise MPFError(f'--min-change: expected grey levels 0..255, got {min_change}')
        self.min_change = float(min_change)
        self._last: np.ndarray | None = None

    def change(self, sad: np.ndarray) -> float:
        if self._last is None:
            return float('inf')
        return float(np.mean(np.abs(sad.astype(np.int16) - self._last.astype(np.int16))))

    def keep(self, sad: np.ndarray) -> bool:
        if self.change(sad) >= self.min_change:
            self._last = np.asarray(sad)
            return True
        return False

    @classmethod
    def select(cls, sad_descriptors, min_change: float) -> np.ndarray:
        """The rows of a whole traverse's SAD descriptors that ``keep`` would keep."""
        changer = cls(min_change)
        return np.array([i for i, d in enumerate(sad_descriptors) if changer.keep(d)], int)


def _neighbour_mean_max(steps: np.ndarray):
    """Per template, the mean and the max of the (finite) steps to its two neighbours:
    template i has the steps i-1 (to i-1) and i (to i+1) of ``steps`` (length N-1)."""
    n = len(steps) + 1
    both = np.full((n, 2), np.nan)
    both[1:, 0] = steps
    both[:-1, 1] = steps
    ok = np.isfinite(both)
    count = ok.sum(axis=1)
    total = np.where(ok, both, 0.0).sum(axis=1)
    mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    peak = np.where(count > 0, np.where(ok, both, -np.inf).max(axis=1), np.nan)
    return mean, peak


def template_spacing(position: np.ndarray, kind: str) -> np.ndarray:
    """``(N,)`` mean metric distance from each template to its neighbours (NaN if none known)."""
    p = np.asarray(position, float)
    if len(p) < 2:
        return np.full(len(p), np.nan)
    return _neighbour_mean_max(metric_steps(p, kind))[0]


def heading_spread(yaw: np.ndarray) -> np.ndarray:
    """``(N,)`` largest heading change (radians) from each template to its neighbours."""
    y = np.asarray(yaw, float)
    if len(y) < 2:
        return np.full(len(y), np.nan)
    return _neighbour_mean_max(np.abs(wrap_angle(np.diff(y))))[1]


#: Variance given to the pose components a place match says nothing about (z, roll, pitch,
#: and yaw for a map without headings): large, so that a filter ignores them.
UNKNOWN_VARIANCE = 1e6


def pose_covariance(spacing: float, confidence: float, radius: int = 1,
                    yaw_spread: float = float('nan')) -> np.ndarray:
    """The 6x6 row-major covariance (x, y, z, roll, pitch, yaw) of a matched template's pose.

    A correct match lies within +-``radius`` templates of the truth, so its position error is
    about ``radius * spacing`` metres (the standard deviation); the match is correct with
    probability ``confidence``, so the variance is divided by it (a match at confidence 0.5
    counts as half the information). Yaw: the heading change to the neighbouring templates
    (``yaw_spread``, radians; at least 0.05 rad) over the confidence; unknown without it.
    """
    c = min(max(float(confidence), 1e-3), 1.0) if math.isfinite(confidence) else 1e-3
    s = float(spacing) if math.isfinite(spacing) and spacing > 0 else 1.0
    var_xy = (radius * s) ** 2 / c
    var_yaw = UNKNOWN_VARIANCE if not math.isfinite(yaw_spread) else \
        max(float(yaw_spread), 0.05) ** 2 / c
    cov = np.zeros((6, 6))
    cov[0, 0] = cov[1, 1] = var_xy
    cov[2, 2] = cov[3, 3] = cov[4, 4] = UNKNOWN_VARIANCE
    cov[5, 5] = var_yaw
    return cov


#: The two-sided normal quantile of ``posterior.INTERVAL_LEVEL`` (0.95): the interval's reach
#: is this many standard deviations of the published position along the route.
Z_INTERVAL = 1.959964


def interval_covariance(positions: np.ndarray, template: int, low: int, high: int,
                        spacing: float, confidence: float, radius: int = 1,
                        yaw_spread: float = float('nan')) -> np.ndarray:
    """The 6x6 row-major covariance of template ``template``'s pose from the interval of
    templates ``low .. high`` that holds the true place with probability
    ``posterior.INTERVAL_LEVEL``: the farthest of their positions from the published one is
    ``Z_INTERVAL`` standard deviations away, so a filter's 95 % bound along the route is the
    interval itself (isotropic in x and y). The standard deviation is at least ``radius``
    template spacings (the confidence radius: a template's place is only known to that),
    ``pose_covariance``'s at full confidence. Yaw as ``pose_covariance``."""
    p = np.asarray(positions, float)
    lo, hi = max(0, int(low)), min(len(p) - 1, int(high))
    here = p[int(template), :2]
    span = p[lo:hi + 1, :2] - here
    span = span[np.isfinite(span).all(axis=1)]
    reach = float(np.sqrt((span ** 2).sum(axis=1)).max()) if len(span) else 0.0
    s = float(spacing) if math.isfinite(spacing) and spacing > 0 else 1.0
    var_xy = max(reach / Z_INTERVAL, max(int(radius), 1) * s) ** 2
    cov = pose_covariance(s, confidence, radius, yaw_spread)
    cov[0, 0] = cov[1, 1] = var_xy
    return cov

"""A built-in, deterministic demo route: reference and query traverses with ground truth.

The "world" is a long procedurally drawn panorama (buildings, windows, poles, foliage-like
texture). A traverse is a sequence of 160x120 views cropped from it along the route:

* reference: one place per frame at constant speed, by day;
* query: the same route with speed changes (slow, a stop, fast), a small viewpoint jitter,
  a night-like condition (darker, gamma, blue tint, sensor noise, slight blur) and, in
  stretches, a disturbance that hurts some methods more than others (a lateral shift, a
  passing occluder, heavy blur, shadows), so that no single method is right everywhere;
* a stretch of the route is a near copy of an earlier one (perceptual aliasing).

``ground_truth[i]`` lists the reference frames within +-``tolerance`` places of query frame i.
Nothing is read from disk; the same seed gives the same pixels on every machine.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

VIEW_W, VIEW_H = 160, 120
STEP_PX = 14


@dataclass
class DemoRoute:
    reference: list[np.ndarray]
    query: list[np.ndarray]
    ground_truth: list[frozenset[int]]
    query_positions: np.ndarray
    segments: list[tuple[int, int, str]]


def _world(n_places: int, rng: np.random.Generator) -> np.ndarray:
    width = n_places * STEP_PX + VIEW_W + 4 * STEP_PX
    sky = np.linspace(200, 150, VIEW_H)[:, None, None] * np.array([0.8, 0.9, 1.0])
    img = np.broadcast_to(sky, (VIEW_H, width, 3)).astype(np.float32).copy()
    ground = int(VIEW_H * 0.78)
    img[ground:] = np.array([90, 85, 80])
    x = 0
    while x < width:
        w = int(rng.integers(18, 60))
        h = int(rng.integers(30, ground - 5))
        colour = rng.uniform(40, 230, 3)
        img[ground - h:ground, x:x + w] = colour
        # windows in a grid
        wx, wy = int(rng.integers(4, 9)), int(rng.integers(5, 10))
        win = rng.uniform(0, 255, 3) * rng.uniform(0.3, 1.0)
        for yy in range(ground - h + 4, ground - 6, wy + 4):
            for xx in range(x + 3, x + w - wx, wx + 4):
                if rng.random() < 0.8:
                    img[yy:yy + wy, xx:xx + wx] = win
        x += w + int(rng.integers(0, 12))
    for _ in range(width // 25):  # poles and trees
        px = int(rng.integers(0, width))
        if rng.random() < 0.5:
            img[int(rng.integers(10, 40)):ground, px:px + 3] = rng.uniform(20, 80)
        else:
            r = int(rng.integers(6, 16))
            cy = int(rng.integers(r + 10, ground - r))
            cv2.circle(img, (px, cy), r, tuple(float(v) for v in rng.uniform(20, 120, 3)
                                                * np.array([0.6, 1.2, 0.5])), -1)
    texture = cv2.GaussianBlur(rng.normal(0, 20, img.shape[:2]).astype(np.float32), (0, 0), 2.5)
    img += texture[:, :, None]
    return np.clip(img, 0, 255).astype(np.uint8)


def _view(world: np.ndarray, pos: float, dx: float = 0.0, dy: float = 0.0,
          zoom: float = 1.0) -> np.ndarray:
    cx = pos * STEP_PX + VIEW_W / 2 + 2 * STEP_PX + dx
    cy = VIEW_H / 2 + dy
    m = np.array([[1 / zoom, 0, cx - VIEW_W / (2 * zoom)],
                  [0, 1 / zoom, cy - VIEW_H / (2 * zoom)]], np.float32)
    return cv2.warpAffine(world, m, (VIEW_W, VIEW_H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


def _night(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    f = img.astype(np.float32) / 255.0
    f = 0.8 * f ** 1.3
    f *= np.array([0.8, 0.9, 1.15], np.float32)
    f += rng.normal(0, 0.01, f.shape).astype(np.float32)
    return np.clip(f * 255, 0, 255).astype(np.uint8)


def _disturb(img: np.ndarray, kind: str, t: float, rng: np.random.Generator) -> np.ndarray:
    out = img.astype(np.float32)
    if kind == 'occluder':  # a vehicle passing close to the camera
        x0 = int((0.1 + 0.5 * t) * VIEW_W)
        out[25:110, x0:x0 + 70] = np.array([30, 30, 40]) + rng.normal(0, 4, 3)
    elif kind == 'grain':  # strong sensor noise at high gain
        out += cv2.GaussianBlur(rng.normal(0, 45, out.shape[:2]).astype(np.float32), (0, 0),
                                0.8)[:, :, None]
    elif kind == 'colour':  # a white-balance failure: channels swapped
        out = out[:, :, ::-1] * np.array([1.0, 0.6, 1.4], np.float32)
    elif kind == 'shadow':
        yy, xx = np.mgrid[0:VIEW_H, 0:VIEW_W]
        band = 0.35 + 0.65 * (np.sin(xx / 9.0 + 6 * t) > 0)
        out *= band[:, :, None]
    return np.clip(out, 0, 255).astype(np.uint8)


def make_demo_route(n_places: int = 240, seed: int = 7, tolerance: int = 2) -> DemoRoute:
    """Build the demo route (about ``n_places`` reference frames and as many query frames)."""
    if n_places < 60:
        raise ValueError(f'the demo route needs at least 60 places, got {n_places}')
    rng = np.random.default_rng(seed)
    world = _world(n_places, rng)
    # perceptual aliasing: places [a, a+L) reappear at [b, b+L)
    a, b, length = int(0.15 * n_places), int(0.62 * n_places), max(8, n_places // 20)
    xa, xb = a * STEP_PX, b * STEP_PX
    span = length * STEP_PX + VIEW_W
    copy = world[:, xa:xa + span].astype(np.int16)
    copy += rng.integers(-6, 7, copy.shape, dtype=np.int16)
    world[:, xb:xb + span] = np.clip(copy, 0, 255).astype(np.uint8)
    reference = [_view(world, p) for p in range(n_places)]

    speeds = []
    profile = [(0.15, 1.0), (0.1, 0.6), (0.03, 0.0), (0.12, 1.0), (0.1, 1.5), (0.05, 0.0),
               (0.2, 0.8), (0.25, 1.2)]
    for share, v in profile:
        speeds += [v] * max(1, int(round(share * n_places)))
    pos = np.cumsum([0.0] + speeds)
    pos = pos[pos <= n_places - 1]

    kinds = ['zoom', 'occluder', 'grain', 'colour']
    seg_len = max(6, n_places // 16)
    segments = []
    starts = np.linspace(0.08, 0.85, 8) * len(pos)
    for j, s in enumerate(starts.astype(int)):
        segments.append((int(s), int(s) + seg_len, kinds[j % len(kinds)]))
    query = []
    for i, p in enumerate(pos):
        dx, dy = 0.07 * VIEW_W + rng.normal(0, 2.0), rng.normal(0, 1.5)
        zoom = 1.0 + rng.normal(0, 0.01)
        kind = next((k for s, e, k in segments if s <= i < e), '')
        if kind == 'zoom':  # the camera passes closer to the facades
            zoom *= 1.25
        img = _night(_view(world, float(p), dx, dy, zoom), rng)
        if kind and kind != 'shift':
            s, e = next((s, e) for s, e, k in segments if s <= i < e)
            img = _disturb(img, kind, (i - s) / max(e - s, 1), rng)
        query.append(img)
    gt = [frozenset(range(max(0, int(round(p)) - tolerance),
                          min(n_places, int(round(p)) + tolerance + 1))) for p in pos]
    return DemoRoute(reference, query, gt, pos, segments)

"""The debug picture: the query frame beside the matched template's stored thumbnail, with the
match drawn on it (what a user watches in rqt_image_view while driving). No ROS imports."""

from __future__ import annotations

import cv2
import numpy as np

HEIGHT = 240
_GREEN, _RED, _GREY = (40, 200, 60), (220, 50, 40), (90, 90, 90)


def _panel(rgb: np.ndarray | None, height: int, label: str) -> np.ndarray:
    if rgb is None:
        out = np.full((height, int(height * 4 / 3), 3), 40, np.uint8)
        cv2.putText(out, label, (8, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (200, 200, 200), 1, cv2.LINE_AA)
        return out
    h, w = rgb.shape[:2]
    return cv2.resize(rgb, (max(1, int(round(w * height / h))), height),
                      interpolation=cv2.INTER_AREA if h > height else cv2.INTER_LINEAR)


def decode_thumbnail(jpeg: bytes) -> np.ndarray | None:
    if not jpeg:
        return None
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def compose(query: np.ndarray, thumbnail: np.ndarray | None, lines: list[str],
            accepted: bool | None, height: int = HEIGHT) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB: query | template, a text bar below, a frame coloured green
    (accepted), red (localized, not accepted) or grey (no match yet)."""
    left = _panel(query, height, 'no frame')
    right = _panel(thumbnail, height, 'no thumbnail in the map' if accepted is not None
                   else 'no match yet')
    gap = np.full((height, 4, 3), 0, np.uint8)
    top = np.concatenate([left, gap, right], axis=1)
    bar = np.zeros((18 * len(lines) + 8, top.shape[1], 3), np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(bar, text, (6, 18 * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
    img = np.concatenate([top, bar], axis=0)
    colour = _GREY if accepted is None else _GREEN if accepted else _RED
    cv2.rectangle(img, (0, 0), (img.shape[1] - 1, img.shape[0] - 1), colour, 3)
    return np.ascontiguousarray(img)

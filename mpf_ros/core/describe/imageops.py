"""Image preparation shared by the extractors: validation, greyscale, resizing, loading."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from mpf_ros.core.errors import ImageError

IMAGE_SUFFIXES = ('.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff', '.ppm', '.pgm')


def check_rgb(image: np.ndarray) -> np.ndarray:
    """Validate a frame: ``(H, W, 3)`` uint8 RGB (or ``(H, W)`` grey, promoted to RGB)."""
    if not isinstance(image, np.ndarray):
        raise ImageError(f'expected a numpy array, got {type(image).__name__}')
    if image.dtype != np.uint8:
        raise ImageError(f'expected dtype uint8, got {image.dtype}')
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ImageError(f'expected an (H, W, 3) RGB image, got shape {image.shape}')
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ImageError(f'expected an image of at least 8x8 pixels, got {image.shape[1]}x'
                         f'{image.shape[0]}')
    return image


def to_grey(rgb: np.ndarray) -> np.ndarray:
    """RGB uint8 -> grey uint8 with the Rec. 601 weights (as MATLAB ``rgb2gray``)."""
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def resize(image: np.ndarray, width: int, height: int, method: str) -> np.ndarray:
    """Resize to ``width`` x ``height``.

    ``'pil-lanczos'`` is PIL's antialiased Lanczos-3, the closest match to MATLAB ``imresize``
    that the authors' code used; ``'area'`` is OpenCV's INTER_AREA (faster, also antialiased).
    """
    if image.shape[1] == width and image.shape[0] == height:
        return image
    if method == 'area':
        interp = cv2.INTER_AREA if width <= image.shape[1] else cv2.INTER_LINEAR
        return cv2.resize(image, (width, height), interpolation=interp)
    return np.asarray(Image.fromarray(image).resize((width, height), Image.Resampling.LANCZOS))


def list_images(folder: Path) -> list[Path]:
    """Image files of ``folder`` in sorted name order (the traverse order)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ImageError(f'expected an image folder, {folder} is not a directory')
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ImageError(f'no images ({", ".join(IMAGE_SUFFIXES)}) in {folder}')
    return files


def load_rgb(path: Path) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageError(f'cannot read image {path}')
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def sensor_noise(rgb: np.ndarray, seed: int, sigma: float = 3.0) -> np.ndarray:
    """The frame as a still camera would deliver it again: independent Gaussian pixel noise of
    ``sigma`` grey levels (deterministic for a ``seed``), clipped to uint8."""
    rng = np.random.default_rng(seed)
    noisy = rgb.astype(np.float32) + rng.normal(0.0, sigma, rgb.shape).astype(np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def viewpoint_shift(rgb: np.ndarray, frac: float) -> np.ndarray:
    """A synthetic change of viewpoint for evaluation (``evaluate --query-viewpoint-shift``):
    the frame's content moved sideways by ``frac`` of its width (``frac > 0``: to the left, as
    a camera turned to the right sees it; ``< 0``: to the right), the strip that comes into view
    filled with the mirror image of the edge next to it. For a pinhole camera that is a yaw of
    about ``frac`` times the horizontal field of view: the scene itself stays where it is, so
    the frame keeps its ground truth (no zoom, which would look like driving forward). A
    stand-in for a traverse recorded from another mounting or the other side of the path, not
    a replacement for one (no parallax, no occlusion). ``frac = 0`` returns the frame
    unchanged."""
    frac = float(frac)
    if not -0.5 < frac < 0.5:
        raise ValueError(f'viewpoint shift: expected a fraction in (-0.5, 0.5), got {frac}')
    if frac == 0.0:
        return rgb
    h, w = rgb.shape[:2]
    move = np.float32([[1.0, 0.0, -frac * w], [0.0, 1.0, 0.0]])
    return cv2.warpAffine(np.ascontiguousarray(rgb), move, (w, h), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT_101)

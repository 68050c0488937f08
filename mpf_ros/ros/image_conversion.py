"""sensor_msgs/Image and CompressedImage -> RGB uint8 arrays, without cv_bridge.

The one place where image messages become arrays. Works on any object with the message's
fields (``height, width, encoding, is_bigendian, step, data``), so it is tested without ROS.

Supported encodings: rgb8, bgr8, rgba8, bgra8, mono8, mono16, 16-bit colour (rgb16, bgr16,
rgba16, bgra16), and the bayer_{rggb,bggr,gbrg,grbg}{8,16} mosaics (demosaiced bilinearly).
16-bit data honour ``is_bigendian`` and are scaled to 8 bits by their top byte (>> 8).
"""

from __future__ import annotations

import cv2
import numpy as np

from mpf_ros.core.errors import ImageError

_CHANNELS = {'rgb8': 3, 'bgr8': 3, 'rgba8': 4, 'bgra8': 4, 'mono8': 1, 'mono16': 1,
             'rgb16': 3, 'bgr16': 3, 'rgba16': 4, 'bgra16': 4}
# OpenCV names the Bayer pattern by the 2x2 block starting at the second row/column, so the
# ROS pattern "rggb" is OpenCV's "BayerBG" (and so on).
_BAYER = {'rggb': cv2.COLOR_BayerBG2RGB, 'bggr': cv2.COLOR_BayerRG2RGB,
          'gbrg': cv2.COLOR_BayerGR2RGB, 'grbg': cv2.COLOR_BayerGB2RGB}

SUPPORTED_ENCODINGS = tuple(_CHANNELS) + tuple(f'bayer_{p}{b}' for p in _BAYER for b in (8, 16))


def _depth(encoding: str) -> int:
    return 2 if encoding.endswith('16') else 1


def image_to_rgb(msg) -> np.ndarray:
    """A sensor_msgs/Image (or lookalike) -> ``(H, W, 3)`` uint8 RGB. Raises ``ImageError``."""
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0:
        raise ImageError(f'zero-sized image ({w}x{h})')
    if enc.startswith('bayer_'):
        pattern, bits = enc[6:10], enc[10:]
        if pattern not in _BAYER or bits not in ('8', '16'):
            raise ImageError(f"unsupported encoding '{msg.encoding}'; expected one of "
                             f'{", ".join(SUPPORTED_ENCODINGS)}')
        channels = 1
    elif enc in _CHANNELS:
        channels = _CHANNELS[enc]
    else:
        raise ImageError(f"unsupported encoding '{msg.encoding}'; expected one of "
                         f'{", ".join(SUPPORTED_ENCODINGS)}')
    depth = _depth(enc)
    row_bytes = w * channels * depth
    data = msg.data
    buf = np.frombuffer(bytes(data) if not isinstance(data, (bytes, bytearray, memoryview,
                                                             np.ndarray)) else data,
                        dtype=np.uint8)
    if step < row_bytes:
        raise ImageError(f'step {step} is smaller than width x channels x bytes = {row_bytes}')
    if buf.size != h * step:
        raise ImageError(f'data length {buf.size} does not match height x step = '
                         f'{h} x {step} = {h * step}')
    rows = buf.reshape(h, step)[:, :row_bytes]
    if depth == 2:
        dt = np.dtype('>u2' if msg.is_bigendian else '<u2')
        px = np.ascontiguousarray(rows).view(dt).reshape(h, w, channels)
        px8 = (px >> 8).astype(np.uint8)
    else:
        px8 = rows.reshape(h, w, channels)
    if enc.startswith('bayer_'):
        return cv2.cvtColor(np.ascontiguousarray(px8[:, :, 0]), _BAYER[enc[6:10]])
    if channels == 1:
        return cv2.cvtColor(np.ascontiguousarray(px8[:, :, 0]), cv2.COLOR_GRAY2RGB)
    if enc.startswith('bgr'):
        return np.ascontiguousarray(px8[:, :, 2::-1])
    return np.ascontiguousarray(px8[:, :, :3])


def compressed_to_rgb(msg) -> np.ndarray:
    """A sensor_msgs/CompressedImage (jpeg/png) -> ``(H, W, 3)`` uint8 RGB."""
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if buf.size == 0:
        raise ImageError('empty compressed image')
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageError(f"cannot decode compressed image (format '{msg.format}', "
                         f'{buf.size} bytes)')
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def rgb_to_image_fields(rgb: np.ndarray) -> dict:
    """The fields of an rgb8 sensor_msgs/Image holding ``rgb`` (for bag writers and tests)."""
    h, w = rgb.shape[:2]
    return {'height': h, 'width': w, 'encoding': 'rgb8', 'is_bigendian': 0, 'step': w * 3,
            'data': np.ascontiguousarray(rgb, dtype=np.uint8).ravel()}

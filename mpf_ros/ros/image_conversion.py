"""sensor_msgs/Image and CompressedImage -> RGB uint8 arrays, without cv_bridge.

The one place where image messages become arrays. Works on any object with the message's
fields (``height, width, encoding, is_bigendian, step, data``), so it is tested without ROS.

Supported encodings: rgb8, bgr8, rgba8, bgra8, mono8, mono16, 16-bit colour (rgb16, bgr16,
rgba16, bgra16), and the bayer_{rggb,bggr,gbrg,grbg}{8,16} mosaics (demosaiced bilinearly).
16-bit data honour ``is_bigendian`` and are scaled to 8 bits by their top byte (>> 8).
Compressed images must hold JPEG or PNG data (recognised by their signature, whatever the
``format`` string says); their size is read from the file header *before* decoding, so a
"decompression bomb" that declares a huge image is refused without allocating it.

Every refusal is an ``ImageError`` that names what was expected and what arrived; nothing else
escapes (OpenCV errors on hostile data are converted), so a caller can count and skip it.
"""

from __future__ import annotations

import re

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
#: Largest frame accepted (pixels): 50 MP, far above any camera a localizer runs at camera
#: rate, far below what would exhaust a robot's memory (a decoded 50 MP frame is 150 MB).
MAX_PIXELS = 50_000_000
_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
_JPEG_SOI = b'\xff\xd8\xff'


def _depth(encoding: str) -> int:
    return 2 if encoding.endswith('16') else 1


def image_to_rgb(msg) -> np.ndarray:
    """A sensor_msgs/Image (or lookalike) -> ``(H, W, 3)`` uint8 RGB. Raises ``ImageError``."""
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ImageError(f'zero-sized image ({w}x{h})')
    _check_pixels(w, h)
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
        if h < 2 or w < 2:
            raise ImageError(f'a Bayer mosaic needs at least 2x2 pixels, got {w}x{h}')
        return cv2.cvtColor(np.ascontiguousarray(px8[:, :, 0]), _BAYER[enc[6:10]])
    if channels == 1:
        return cv2.cvtColor(np.ascontiguousarray(px8[:, :, 0]), cv2.COLOR_GRAY2RGB)
    if enc.startswith('bgr'):
        return np.ascontiguousarray(px8[:, :, 2::-1])
    return np.ascontiguousarray(px8[:, :, :3])


def refusal_kind(reason: str) -> str:
    """A refusal message with its numbers and hex dumps masked: the kind of refusal, which the
    node rate-limits its log by (one line per kind and period, whatever the sizes)."""
    return re.sub(r'\b[0-9a-f]{8,}\b|\d+(\.\d+)?', '#', reason)[:120]


def _check_pixels(w: int, h: int) -> None:
    if w * h > MAX_PIXELS:
        raise ImageError(f'image of {w}x{h} = {w * h / 1e6:.0f} MP is larger than the '
                         f'{MAX_PIXELS / 1e6:.0f} MP this node accepts')


def _png_size(buf: bytes) -> tuple[int, int]:
    # signature (8) + IHDR length (4) + b'IHDR' (4) + width (4) + height (4)
    if len(buf) < 24 or buf[12:16] != b'IHDR':
        raise ImageError(f'truncated PNG: {len(buf)} bytes, no IHDR header')
    return int.from_bytes(buf[16:20], 'big'), int.from_bytes(buf[20:24], 'big')


def _jpeg_size(buf: bytes) -> tuple[int, int]:
    """Width and height from the first start-of-frame marker (SOF0..SOF15 but DHT, JPG, DAC)."""
    i, n = 2, len(buf)
    while i + 4 <= n:
        if buf[i] != 0xFF:
            raise ImageError(f'corrupt JPEG: no marker at byte {i}')
        marker = buf[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD7:  # stand-alone markers
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            break
        length = int.from_bytes(buf[i + 2:i + 4], 'big')
        if length < 2:
            raise ImageError(f'corrupt JPEG: segment length {length} at byte {i}')
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                break
            return int.from_bytes(buf[i + 7:i + 9], 'big'), int.from_bytes(buf[i + 5:i + 7], 'big')
        i += 2 + length
    raise ImageError(f'truncated or corrupt JPEG: no frame header in {n} bytes')


def compressed_to_rgb(msg) -> np.ndarray:
    """A sensor_msgs/CompressedImage (JPEG or PNG data) -> ``(H, W, 3)`` uint8 RGB."""
    raw = bytes(msg.data)
    if not raw:
        raise ImageError('empty compressed image')
    if raw.startswith(_PNG_SIGNATURE):
        kind, (w, h) = 'PNG', _png_size(raw)
    elif raw.startswith(_JPEG_SOI):
        kind, (w, h) = 'JPEG', _jpeg_size(raw)
    else:
        raise ImageError(f"unsupported compressed data (format '{msg.format}'): expected JPEG "
                         f'or PNG, got {len(raw)} bytes starting with {raw[:8].hex()}')
    if w <= 0 or h <= 0:
        raise ImageError(f'{kind} header declares a zero-sized image ({w}x{h})')
    _check_pixels(w, h)
    try:
        bgr = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8),
                           cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    except cv2.error as err:
        raise ImageError(f'cannot decode {kind} image ({len(raw)} bytes): '
                         f'{str(err).strip().splitlines()[-1]}') from err
    if bgr is None:
        raise ImageError(f"cannot decode {kind} image (format '{msg.format}', {len(raw)} "
                         'bytes): truncated or corrupt')
    if bgr.shape[:2] != (h, w):
        raise ImageError(f'{kind} decoded to {bgr.shape[1]}x{bgr.shape[0]}, its header says '
                         f'{w}x{h}')
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def rgb_to_image_fields(rgb: np.ndarray) -> dict:
    """The fields of an rgb8 sensor_msgs/Image holding ``rgb`` (for bag writers and tests)."""
    h, w = rgb.shape[:2]
    return {'height': h, 'width': w, 'encoding': 'rgb8', 'is_bigendian': 0, 'step': w * 3,
            'data': np.ascontiguousarray(rgb, dtype=np.uint8).ravel()}

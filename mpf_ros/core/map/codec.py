"""Compact descriptor storage: what a map holds per template on disk.

``compact`` (the default of ``build-map``, about 6.5 KB a template with all four methods):

* SAD: uint8 as extracted (lossless).
* HOG: 4 bits per value. Each row is scaled by its own maximum, and the 16 levels are a
  Lloyd-Max (1-D k-means) codebook fitted on the map's own values, so the levels sit where the
  values are (most HOG bins are small). Cosine distances stay within about 1e-3 of the float32
  ones (the spread of the distances over a map is about 0.06).
* CNN: float16 (relative error about 4e-4 of the largest value).
* CNN-D: uint8 positions when the feature-map grid is under 256 cells a side (lossless).

``lossless`` stores every method as extracted (format version 1's layout).

Everything here is deterministic: the same descriptors give the same bytes (fixed codebook
initialisation, fixed iterations, a fixed subsample), so cluster builds stay byte-identical.
"""

from __future__ import annotations

import numpy as np

CODECS = ('compact', 'lossless')
#: How each method is stored under each codec (the ``codec`` entry of a map's header).
ENCODINGS = {
    'compact': {'sad': 'raw', 'hog': 'q4', 'cnn': 'f16', 'cnnd': 'u8'},
    'lossless': {'sad': 'raw', 'hog': 'raw', 'cnn': 'raw', 'cnnd': 'raw'},
}
LEVELS = 16
_FIT_VALUES = 2_000_000  # values the codebook is fitted on (evenly spaced rows)
_FIT_ITERATIONS = 25


def fit_levels(x: np.ndarray) -> np.ndarray:
    """The 16 Lloyd-Max levels of values ``x`` in [0, 1] (float32, increasing)."""
    rows = x.shape[0]
    take = max(1, min(rows, _FIT_VALUES // max(x.shape[1], 1)))
    sample = np.asarray(x[np.linspace(0, rows - 1, take).astype(np.int64)], np.float64).ravel()
    levels = (np.arange(LEVELS) / (LEVELS - 1)) ** 2  # start dense near 0
    for _ in range(_FIT_ITERATIONS):
        cut = (levels[1:] + levels[:-1]) / 2
        code = np.searchsorted(cut, sample)
        sums = np.bincount(code, weights=sample, minlength=LEVELS)
        counts = np.bincount(code, minlength=LEVELS)
        levels = np.where(counts > 0, sums / np.maximum(counts, 1), levels)
        levels = np.sort(levels)
    return levels.astype(np.float32)


def encode_q4(a: np.ndarray, chunk: int = 8192) -> dict[str, np.ndarray]:
    """``(N, D)`` non-negative float -> ``q4`` codes ``(N, ceil(D / 2))`` uint8 (two values a
    byte, low nibble first), ``scale`` ``(N,)`` float32 (each row's maximum) and ``levels``."""
    n, d = a.shape
    scale = np.empty(n, np.float32)
    for s in range(0, n, chunk):
        scale[s:s + chunk] = np.asarray(a[s:s + chunk], np.float32).max(axis=1, initial=0.0)
    safe = np.where(scale > 0, scale, 1.0).astype(np.float32)
    levels = fit_levels(_Scaled(a, safe)) if n else np.zeros(LEVELS, np.float32)
    cut = ((levels[1:] + levels[:-1]) / 2).astype(np.float32)
    codes = np.empty((n, (d + 1) // 2), np.uint8)
    for s in range(0, n, chunk):
        x = np.asarray(a[s:s + chunk], np.float32) / safe[s:s + chunk, None]
        c = np.searchsorted(cut, x).astype(np.uint8)
        if d % 2:
            c = np.concatenate([c, np.zeros((c.shape[0], 1), np.uint8)], axis=1)
        codes[s:s + chunk] = c[:, 0::2] | (c[:, 1::2] << 4)
    return {'q4': codes, 'scale': scale, 'levels': levels}


class _Scaled:
    """Rows of ``a`` divided by their scale, read lazily (for fitting the codebook)."""

    def __init__(self, a, scale):
        self.a, self.scale, self.shape = a, scale, a.shape

    def __getitem__(self, rows):
        return np.asarray(self.a[rows], np.float32) / self.scale[rows, None]


def decode_q4(codes: np.ndarray, scale: np.ndarray, levels: np.ndarray, d: int) -> np.ndarray:
    """Inverse of ``encode_q4`` for the rows given: ``(n, d)`` float32 (two OpenCV table
    lookups a byte, then the row scales)."""
    import cv2
    codes = np.ascontiguousarray(codes, dtype=np.uint8)
    n, half = codes.shape
    b = np.arange(256)
    lv = np.asarray(levels, np.float32)
    out = np.empty((n, 2 * half), np.float32)
    if n:
        out[:, 0::2] = cv2.LUT(codes, lv[b & 15].reshape(1, 256))
        out[:, 1::2] = cv2.LUT(codes, lv[b >> 4].reshape(1, 256))
    out = out[:, :d]
    out *= np.asarray(scale, np.float32)[:, None]
    return out


def _pair_table(levels: np.ndarray) -> np.ndarray:
    """``(256, 2)`` float32: the two values a byte codes."""
    b = np.arange(256)
    return np.stack([levels[b & 15], levels[b >> 4]], axis=1).astype(np.float32)


def encode(method: str, a: np.ndarray, encoding: str) -> dict[str, np.ndarray]:
    """Members (suffix -> array) that store method ``method``'s descriptors ``a``."""
    if encoding == 'raw':
        return {'': a}
    if encoding == 'q4':
        return encode_q4(a)
    if encoding == 'f16':
        return {'f16': np.asarray(a, np.float16)}
    if encoding == 'u8':
        return {'u8': np.asarray(a, np.uint8)}
    raise ValueError(f'unknown encoding {encoding!r}')


def can_encode(method: str, a: np.ndarray, encoding: str) -> bool:
    """Whether ``encoding`` holds ``a`` (uint8 CNN-D positions need a grid under 256)."""
    if encoding == 'u8':
        return a.size == 0 or (int(a.min()) >= 0 and int(a.max()) <= 255)
    if encoding == 'q4':
        return a.size == 0 or float(np.min(a)) >= 0.0
    return True


#: Bytes of a memory-mapped map read by ``StoredDescriptors.chunks`` between two releases.
RELEASE_EVERY = 256 * 2 ** 20
#: The dtype each method's descriptors have once decoded (the extractors' output).
DECODED_DTYPES = {'sad': np.uint8, 'hog': np.float32, 'cnn': np.float32, 'cnnd': np.int16}


class StoredDescriptors:
    """One method's descriptors as stored (possibly memory-mapped and encoded), read by rows.

    ``rows(index)`` decodes the rows an index selects (a slice or an index array) into the
    extractor's dtype; ``array()`` decodes everything (a new array, unless stored raw).
    ``shape`` and ``dtype`` are those of the decoded descriptors.
    """

    def __init__(self, method: str, encoding: str, members: dict[str, np.ndarray],
                 shape: tuple[int, ...]) -> None:
        self.method, self.encoding, self.members = method, encoding, members
        self.shape = tuple(int(v) for v in shape)
        self.dtype = np.dtype(DECODED_DTYPES[method])

    @property
    def nbytes_stored(self) -> int:
        return int(sum(a.nbytes for a in self.members.values()))

    def __len__(self) -> int:
        return self.shape[0]

    def rows(self, index) -> np.ndarray:
        enc, m = self.encoding, self.members
        if enc == 'raw':
            return np.asarray(m[''][index])
        if enc == 'q4':
            codes = m['q4'][index]
            scale = m['scale'][index]
            if codes.ndim == 1:
                return decode_q4(codes[None], np.atleast_1d(scale), m['levels'],
                                 self.shape[1])[0]
            return decode_q4(codes, scale, m['levels'], self.shape[1])
        if enc in ('f16', 'u8'):
            return np.asarray(m[enc][index]).astype(self.dtype)
        raise ValueError(f'unknown encoding {enc!r}')

    def array(self, chunk: int = 8192) -> np.ndarray:
        if self.encoding == 'raw':
            return np.asarray(self.members[''])
        out = np.empty(self.shape, self.dtype)
        for s in range(0, self.shape[0], chunk):
            out[s:s + chunk] = self.rows(slice(s, s + chunk))
        return out

    def release(self) -> None:
        """Drop the memory-mapped pages read so far from this process (they stay in the
        page cache): a pass over the whole map at load time does not stay in the RSS."""
        import mmap
        for part in self.members.values():
            handle = getattr(part, '_mmap', None)
            if handle is not None and hasattr(handle, 'madvise'):
                try:
                    handle.madvise(mmap.MADV_DONTNEED)
                except (OSError, ValueError):
                    pass

    def chunks(self, chunk: int = 8192):
        """``(start, decoded rows)`` over the whole array, ``chunk`` rows at a time. The
        memory-mapped pages read are handed back every ``RELEASE_EVERY`` bytes, so that a
        pass over a large map does not hold the map in the process's memory."""
        per_row = max(1, self.nbytes_stored // max(self.shape[0], 1))
        since = 0
        for s in range(0, self.shape[0], chunk):
            yield s, self.rows(slice(s, s + chunk))
            since += chunk * per_row
            if since >= RELEASE_EVERY:
                self.release()
                since = 0
        self.release()

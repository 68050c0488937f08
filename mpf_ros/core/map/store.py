"""The template store: a reference map on disk.

File format (``FORMAT_VERSION`` 3, which added the verification cells; version 1 and 2 maps
still load, without them): an uncompressed NumPy ``.npz``
(a zip archive of ``.npy`` members, each starting on a 64-byte boundary so that it can be
memory-mapped) written with ``allow_pickle=False`` and read the same way. Members:

* ``header``: UTF-8 JSON as a uint8 array: ``format``, ``format_version``, ``n_templates``,
  ``methods``, ``extractor`` (the full ``ExtractorConfig``), ``network`` (identity, weights
  SHA-256, channels, grid), ``names``, ``position_kind``, ``source``, ``created``,
  ``frame_size`` (width, height of the reference frames; optional, absent in older maps), and
  for each other member its shape, dtype and SHA-256.
* ``desc_<method>[_<part>]``: the descriptors, stored as the header's ``codec`` says
  (``core/map/codec.py``): ``raw`` as extracted (sad ``(N, 2048)`` uint8, hog ``(N, 6156)`` float32,
  cnn ``(N, 5C)`` float32, raw and unstandardised, cnnd ``(N, C, 2)`` int16; version 1 maps hold
  only these), ``q4`` (hog: ``desc_hog_q4``, ``desc_hog_scale``, ``desc_hog_levels``), ``f16``
  (cnn: ``desc_cnn_f16``), ``u8`` (cnnd: ``desc_cnnd_u8``).
* ``timestamps`` ``(N,)`` float64 seconds (NaN when unknown), ``positions`` ``(N, 2)`` float64
  (x, y in metres or lat, lon in degrees; NaN when unknown), ``yaw`` ``(N,)`` float64 radians
  (optional: maps built with poses from a bag), ``frame_ids`` in the header (optional: the
  pose frame of each template).
* ``thumbs_jpeg`` (all thumbnails' JPEG bytes, concatenated) and ``thumbs_offsets`` ``(N + 1,)``
  int64 (optional): a small picture of each template for the debug image.
* ``verify_codes`` ``(N, h * w, D)`` int8 and ``verify_basis`` ``(C, D)`` float32 (optional;
  the header's ``verification`` gives ``block`` and ``grid``): the dense cells that geometric
  verification matches (``core/decide/verify.py``), projected onto the map's own leading directions.
  A query traverse's descriptor file holds them in all ``C`` channels, without a basis.

Writes go to a temporary file in the same folder, are fsynced, then renamed over the target, so
a crash never leaves a partial file under the map's name.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import struct
import tempfile
import time
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from mpf_ros.core.map.codec import CODECS, ENCODINGS, StoredDescriptors, can_encode, encode
from mpf_ros.core.config import ALL_METHODS, ExtractorConfig
from mpf_ros.core.errors import ImageError, MapCompatibilityError, MapFormatError
from mpf_ros.core.describe.cells import Cells
from mpf_ros.core.map.segments import Segments

FORMAT_NAME = 'mpf_ros.template_store'
FORMAT_VERSION = 3
#: Versions this release reads (1: every descriptor raw, no ``codec`` in the header; 2: no
#: verification cells).
READABLE_VERSIONS = (1, 2, 3)
#: Maps of this many bytes or more are memory-mapped by default (``TemplateStore.load``).
MMAP_FROM = 256 * 2 ** 20
#: Members start on multiples of this many bytes (memory-mapped arrays are then aligned).
ALIGN = 64
#: Largest relative difference of aspect ratio between a frame and the map's frames (5 %: a
#: few rows of cropping or letterboxing pass, 4:3 against 16:9 does not).
ASPECT_TOLERANCE = 0.05
_DTYPES = {'sad': np.uint8, 'hog': np.float32, 'cnn': np.float32, 'cnnd': np.int16}


def _write_npz(f, arrays: Mapping[str, np.ndarray]) -> None:
    """What ``np.savez`` writes (an uncompressed zip of ``.npy`` members, which ``np.load``
    reads), with every member dated 1980-01-01: the same map content gives the same bytes,
    whenever and wherever it is written (``np.savez`` stamps members with the wall clock).
    Each member's local header is padded (an extra field, which zip readers skip) so that its
    ``.npy`` data starts on a multiple of ``ALIGN`` bytes: numpy pads the ``.npy`` header to
    64 bytes, so the array data is aligned too and can be memory-mapped as it is."""
    with zipfile.ZipFile(f, 'w', compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, a in arrays.items():
            info = zipfile.ZipInfo(f'{name}.npy', date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED
            # local header: 30 bytes + name + extra + 20 (the zip64 field zipfile adds)
            start = zf.fp.tell() + 30 + len(info.filename.encode()) + 20 + 4
            info.extra = struct.pack('<HH', _PAD_FIELD, (-start) % ALIGN) + \
                b'\0' * ((-start) % ALIGN)
            with zf.open(info, 'w', force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(a), allow_pickle=False)


_PAD_FIELD = 0xD935  # the extra-field id Android's zipalign uses for the same purpose


def _read_members(path: Path, mmap: bool) -> tuple[dict[str, Any], dict[str, np.ndarray],
                                                    dict[str, tuple[int, int]]]:
    """The header and every array of a map file: ``(header, arrays, spans)``, ``spans[k]`` the
    byte range of member ``k``'s array data. With ``mmap`` the arrays are read-only
    memory maps of the file (nothing is read until used), else they are read into memory."""
    size = path.stat().st_size
    arrays: dict[str, np.ndarray] = {}
    spans: dict[str, tuple[int, int]] = {}
    with zipfile.ZipFile(path) as zf, open(path, 'rb') as fh:
        for info in zf.infolist():
            if not info.filename.endswith('.npy'):
                raise MapFormatError(f'{path}: unexpected member {info.filename!r}')
            if info.compress_type != zipfile.ZIP_STORED:
                raise MapFormatError(f'{path}: member {info.filename!r} is compressed; '
                                     'rebuild the map with build-map')
            fh.seek(info.header_offset)
            local = fh.read(30)
            if len(local) != 30 or local[:4] != b'PK\x03\x04':
                raise MapFormatError(f'{path}: member {info.filename!r}: bad local header')
            name_len, extra_len = struct.unpack('<HH', local[26:30])
            start = info.header_offset + 30 + name_len + extra_len
            key = info.filename[:-4]
            if key == 'header' or not mmap:
                # the zip CRC of the whole member (the header has no SHA-256 of its own; the
                # arrays' SHA-256 is checked by the caller)
                fh.seek(start)
                raw = fh.read(info.file_size)
                if len(raw) != info.file_size or zlib.crc32(raw) != info.CRC:
                    raise MapFormatError(f'{path}: member {info.filename!r} is corrupted or '
                                         'truncated (CRC mismatch)')
            fh.seek(start)
            version = np.lib.format.read_magic(fh)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read(fh)
            if dtype.hasobject or fortran:
                raise MapFormatError(f'{path}: member {info.filename!r} is not a plain array')
            offset = fh.tell()
            nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            if offset + nbytes > size:
                raise MapFormatError(f'{path}: member {info.filename!r} runs past the end of '
                                     f'the file ({offset + nbytes} > {size} bytes): truncated')
            spans[key] = (offset, nbytes)
            if mmap and nbytes > 0 and offset % dtype.alignment == 0:
                arrays[key] = np.memmap(path, dtype=dtype, mode='r', offset=offset, shape=shape)
            else:
                data = fh.read(nbytes)
                if len(data) != nbytes:
                    raise MapFormatError(f'{path}: member {info.filename!r} is truncated')
                arrays[key] = np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if 'header' not in arrays:
        raise MapFormatError(f'{path}: not an mpf_ros map (no header)')
    header = json.loads(bytes(np.asarray(arrays.pop('header'))).decode('utf-8'))
    return header, arrays, spans


def _sha_span(path: Path, span: tuple[int, int], chunk: int = 1 << 24) -> str:
    """SHA-256 of ``span`` (offset, length) of a file, read in chunks (bounded memory)."""
    h = hashlib.sha256()
    offset, left = span
    with open(path, 'rb') as f:
        f.seek(offset)
        while left > 0:
            data = f.read(min(chunk, left))
            if not data:
                break
            h.update(data)
            left -= len(data)
    return h.hexdigest()


def build_time() -> float:
    """The ``created`` time of a new map: ``SOURCE_DATE_EPOCH`` when set (the reproducible
    builds convention: then a map's bytes depend only on its inputs), else now."""
    env = os.environ.get('SOURCE_DATE_EPOCH')
    if env:
        try:
            return float(int(env))
        except ValueError as err:
            raise MapFormatError(f'SOURCE_DATE_EPOCH: expected integer seconds, got {env!r}') \
                from err
    return time.time()


def _sha(a: np.ndarray) -> str:
    """SHA-256 of an array's bytes in C order (hashed through its buffer: no copy)."""
    return hashlib.sha256(np.ascontiguousarray(a).data).hexdigest()


class DescriptorMap(Mapping):
    """``method -> (N, ...) descriptors`` of a loaded map, decoded on first access and kept.

    A map of 100 000 templates holds its HOG in 4-bit codes (300 MB); decoded it would be
    2.4 GB of float32. What must not hold everything at once (the matchers, the fast path)
    reads rows through ``stored(method)`` instead, which decodes only the rows asked for."""

    def __init__(self, stored: Mapping[str, StoredDescriptors]) -> None:
        self._stored = dict(stored)
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, method: str) -> np.ndarray:
        if method not in self._cache:
            self._cache[method] = self._stored[method].array()
        return self._cache[method]

    def __contains__(self, method) -> bool:  # Mapping's own would decode the method
        return method in self._stored

    def __iter__(self):
        return iter(self._stored)

    def __len__(self) -> int:
        return len(self._stored)

    def stored(self, method: str) -> StoredDescriptors:
        return self._stored[method]


@dataclass
class TemplateStore:
    """A reference map: per-method descriptors of N templates plus their metadata."""

    extractor: ExtractorConfig
    network: dict[str, Any]
    descriptors: dict[str, np.ndarray]
    names: list[str]
    timestamps: np.ndarray
    positions: np.ndarray | None = None
    position_kind: str = ''
    source: str = ''
    created: float = field(default_factory=build_time)
    stats: dict[str, Any] = field(default_factory=dict)
    frame_size: tuple[int, int] | None = None  # (width, height) of the reference frames
    yaw: np.ndarray | None = None               # (N,) radians, maps with poses
    frame_ids: list[str] | None = None          # pose frame of each template
    thumbnails: tuple[np.ndarray, np.ndarray] | None = None  # (jpeg bytes, offsets (N + 1,))
    codec: str = 'lossless'                     # how ``save`` stores the descriptors
    verification: Cells | None = None           # the cells geometric verification matches
    segments: Segments | None = None            # where the map is continuous (None: one stretch)
    path: Path | None = None                    # the file it was loaded from, if any
    # SHA-256 over the checksums of the members of the file it was loaded from ('' for a map
    # built in memory); not an init field, so a store derived by dataclasses.replace (a
    # subset, a merge) does not inherit it
    content_id: str = field(default='', init=False)

    def stored(self, method: str) -> StoredDescriptors:
        """Method ``method``'s descriptors as stored, read by rows (``StoredDescriptors``)."""
        d = self.descriptors
        if isinstance(d, DescriptorMap):
            return d.stored(method)
        a = d[method]
        return StoredDescriptors(method, 'raw', {'': a}, a.shape)

    def check_frame(self, width: int, height: int, tolerance: float = ASPECT_TOLERANCE) -> None:
        """Refuse a frame whose aspect ratio is not the reference camera's (a frame of another
        camera, or cropped or rotated differently, would be squeezed into the descriptor grid
        and matched anyway, silently wrong). Another resolution at the same aspect is fine:
        every method resizes to its own fixed size. No check for maps without a frame size."""
        if self.frame_size is None or tolerance < 0:
            return
        mw, mh = self.frame_size
        ratio = (width / height) / (mw / mh)
        if abs(ratio - 1.0) > tolerance:
            raise ImageError(
                f'frame of {width}x{height} (aspect {width / height:.3f}) does not match the '
                f'map, built from {mw}x{mh} frames (aspect {mw / mh:.3f}): expected frames of the '
                'same camera geometry (any resolution at the same aspect ratio)')

    @property
    def n_templates(self) -> int:
        return len(self.names)

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(m for m in ALL_METHODS if m in self.descriptors)

    @property
    def cnnd_grid(self) -> tuple[int, int] | None:
        grid = self.network.get('grid')
        return (int(grid[0]), int(grid[1])) if grid else None

    def subset(self, index, holes: bool = False) -> 'TemplateStore':
        """The templates ``index`` (a slice or index array) selects, as a new store, in the
        segments they were in; with ``holes``, a template right after left-out ones starts a
        segment (``Segments.subset``: a stretch cut out of the route)."""
        names = np.asarray(self.names, dtype=object)[index]
        rows = np.arange(self.n_templates)[index]
        if isinstance(index, slice):
            index = rows
        thumbs = None
        if self.thumbnails is not None:
            parts = [self.thumbnail_bytes(int(i)) for i in rows]
            thumbs = pack_thumbnails(parts)
        return dataclasses.replace(
            self, descriptors={m: np.ascontiguousarray(self.stored(m).rows(index))
                               for m in self.descriptors},
            names=[str(n) for n in names], timestamps=np.asarray(self.timestamps)[index],
            positions=None if self.positions is None else np.asarray(self.positions)[index],
            yaw=None if self.yaw is None else np.asarray(self.yaw)[index],
            frame_ids=None if self.frame_ids is None else [self.frame_ids[int(i)] for i in rows],
            thumbnails=thumbs,
            verification=None if self.verification is None else self.verification.subset(rows),
            segments=self.segmentation.subset(rows, holes))

    @property
    def segmentation(self) -> Segments:
        """The map's segments (``core/map/segments.py``): one for a map that holds none."""
        if self.segments is None:
            return Segments.one(max(self.n_templates, 1))
        return self.segments

    def places(self) -> Segments:
        """The segments, knowing the templates' positions where the map has them
        (``Segments.with_positions``): what the engines match over."""
        return self.segmentation.with_positions(self.positions, self.position_kind)

    def thumbnail_bytes(self, index: int) -> bytes:
        """The JPEG bytes of template ``index``'s thumbnail (b'' when the map has none)."""
        if self.thumbnails is None:
            return b''
        data, offsets = self.thumbnails
        return bytes(data[int(offsets[index]):int(offsets[index + 1])])

    @property
    def has_poses(self) -> bool:
        """x, y positions in metres (a heading too when ``yaw`` is set): what /mpf/pose needs."""
        return self.positions is not None and self.position_kind == 'xy'

    def bytes_per_template(self) -> float:
        """Descriptor bytes per template as held (encoded, for a loaded compact map)."""
        total = sum(self.stored(m).nbytes_stored for m in self.descriptors)
        return total / max(self.n_templates, 1)

    def validate(self) -> None:
        """Check internal consistency; raises ``MapFormatError``."""
        n = self.n_templates
        if n < 1:
            raise MapFormatError('the map holds no templates')
        cfg = self.extractor
        expected = {'sad': (n, cfg.sad.width * cfg.sad.height), 'hog': (n, cfg.hog.length)}
        channels = self.network.get('channels')
        if channels:
            expected['cnn'] = (n, 5 * int(channels))
            expected['cnnd'] = (n, int(channels), 2)
        for m in self.descriptors:
            if m not in _DTYPES:
                raise MapFormatError(f'unknown method {m!r} in map')
            a = self.stored(m)
            if a.dtype != _DTYPES[m]:
                raise MapFormatError(f'{m}: expected dtype {np.dtype(_DTYPES[m])}, found {a.dtype}')
            if m in expected and a.shape != expected[m]:
                raise MapFormatError(f'{m}: expected descriptors of shape {expected[m]}, found '
                                     f'{a.shape}')
        if self.timestamps.shape != (n,):
            raise MapFormatError(f'timestamps: expected shape ({n},), found '
                                 f'{self.timestamps.shape}')
        if self.positions is not None and self.positions.shape != (n, 2):
            raise MapFormatError(f'positions: expected shape ({n}, 2), found '
                                 f'{self.positions.shape}')
        if self.segments is not None and self.segments.n != n:
            raise MapFormatError(f'segments: they cover {self.segments.n} templates, the map '
                                 f'holds {n}')
        if self.yaw is not None and np.shape(self.yaw) != (n,):
            raise MapFormatError(f'yaw: expected shape ({n},), found {np.shape(self.yaw)}')
        if self.frame_ids is not None and len(self.frame_ids) != n:
            raise MapFormatError(f'frame_ids: expected {n}, found {len(self.frame_ids)}')
        if self.verification is not None:
            try:
                self.verification.check(n)
            except ValueError as err:
                raise MapFormatError(str(err)) from err
        if self.thumbnails is not None:
            data, offsets = self.thumbnails
            if offsets.shape != (n + 1,) or offsets[0] != 0 or offsets[-1] != data.size or \
                    np.any(np.diff(offsets) < 0):
                raise MapFormatError(f'thumbnails: offsets of shape {offsets.shape} do not '
                                     f'describe {n} thumbnails in {data.size} bytes')

    def check_compatible(self, extractor: ExtractorConfig, network: Mapping[str, Any] | None,
                         methods: Sequence[str],
                         frame_size: tuple[int, int] | None = None) -> None:
        """Refuse a query configuration that would compare unlike descriptors (and, with
        ``frame_size``, a query traverse of another camera geometry)."""
        if frame_size is not None:
            try:
                self.check_frame(*frame_size)
            except ImageError as err:
                raise MapCompatibilityError(f'the query traverse: {err}') from err
        missing = [m for m in methods if m not in self.descriptors]
        if missing:
            raise MapCompatibilityError(
                f'the map holds methods {list(self.methods)}, but {missing} were requested')
        mine, theirs = self.extractor.descriptor_dict(), extractor.descriptor_dict()
        if any(m in ('cnn', 'cnnd') for m in methods):
            keys = ['cnn', 'resize', 'crop_bottom']
        else:
            keys = ['resize', 'crop_bottom']
        keys += [m for m in ('sad', 'hog') if m in methods]
        diffs = [f'{k}: map {mine[k]} vs query {theirs[k]}' for k in keys if mine[k] != theirs[k]]
        if diffs:
            raise MapCompatibilityError('the map was built with other settings: ' +
                                        '; '.join(diffs))
        if network is not None and any(m in ('cnn', 'cnnd') for m in methods):
            for key in ('identity', 'weights_sha256', 'channels', 'grid'):
                if self.network.get(key) != network.get(key):
                    raise MapCompatibilityError(
                        f'the map was built with another network: {key} is '
                        f'{self.network.get(key)!r} in the map, {network.get(key)!r} now')

    def save(self, path: Path, codec: str | None = None) -> None:
        """Write atomically (temp file + fsync + rename). ``codec``: ``'compact'`` (about
        6.5 KB a template) or ``'lossless'`` (descriptors as extracted, about 31 KB); the
        store's own ``codec`` when None (``core/map/codec.py``)."""
        codec = self.codec if codec is None else codec
        if codec not in CODECS:
            raise MapFormatError(f'codec: expected one of {CODECS}, got {codec!r}')
        self.validate()
        path = Path(path)
        arrays: dict[str, np.ndarray] = {}
        encodings: dict[str, str] = {}
        for m in self.descriptors:
            held = self.stored(m)
            enc = ENCODINGS[codec][m]
            if held.encoding == enc:  # already stored so: keep the bytes as they are
                parts = held.members
            else:
                a = held.array()
                if not can_encode(m, a, enc):
                    enc = 'raw'
                parts = encode(m, a, enc)
            encodings[m] = enc
            for suffix, a in parts.items():
                arrays[f'desc_{m}_{suffix}' if suffix else f'desc_{m}'] = np.ascontiguousarray(a)
        arrays['timestamps'] = np.asarray(self.timestamps, dtype=np.float64)
        if self.positions is not None:
            arrays['positions'] = np.asarray(self.positions, dtype=np.float64)
        if self.yaw is not None:
            arrays['yaw'] = np.asarray(self.yaw, dtype=np.float64)
        if self.thumbnails is not None:
            arrays['thumbs_jpeg'] = np.asarray(self.thumbnails[0], dtype=np.uint8)
            arrays['thumbs_offsets'] = np.asarray(self.thumbnails[1], dtype=np.int64)
        cells = self.verification
        if cells is not None:
            arrays['verify_codes'] = np.ascontiguousarray(cells.codes)
            if cells.basis is not None:
                arrays['verify_basis'] = np.ascontiguousarray(cells.basis)
        header = {
            'format': FORMAT_NAME, 'format_version': FORMAT_VERSION,
            'n_templates': self.n_templates, 'methods': list(self.methods),
            'extractor': self.extractor.to_dict(), 'network': dict(self.network),
            'names': list(self.names), 'position_kind': self.position_kind,
            'source': self.source, 'created': self.created, 'stats': dict(self.stats),
            'frame_size': list(self.frame_size) if self.frame_size else None,
            'frame_ids': list(self.frame_ids) if self.frame_ids is not None else None,
            'verification': None if cells is None else
            {'block': cells.block, 'grid': list(cells.grid)},
            'codec': encodings,
            'descriptor_shapes': {m: list(self.stored(m).shape) for m in self.descriptors},
            'arrays': {k: {'shape': list(a.shape), 'dtype': str(a.dtype), 'sha256': _sha(a)}
                       for k, a in arrays.items()},
        }
        if self.segments is not None and not self.segments.single:
            header['segments'] = self.segments.to_list()  # one stretch: no key (older maps')
        arrays['header'] = np.frombuffer(json.dumps(header).encode('utf-8'), dtype=np.uint8)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
        try:
            with os.fdopen(fd, 'wb') as f:
                _write_npz(f, arrays)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        try:
            dfd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass

    @classmethod
    def load(cls, path: Path, mmap: bool | None = None) -> 'TemplateStore':
        """Read and verify a map; raises ``MapFormatError`` saying what is wrong.

        With ``mmap`` the descriptor arrays are memory maps of the file: every member's
        SHA-256 is checked by reading the file once in 16 MB chunks, and afterwards only the
        pages that matching touches are read (a map of 100 000 templates loads in bounded
        memory). Without it, every member is read into memory. ``None`` (the default): memory
        maps for files of ``MMAP_FROM`` bytes or more. A memory-mapped file must be replaced
        atomically (``build-map`` writes a new file and renames it; ``mv`` does too): a file
        truncated in place under a running process makes its next read of the map fail."""
        path = Path(path)
        if not path.is_file():
            raise MapFormatError(f'map file {path} does not exist')
        if mmap is None:
            mmap = path.stat().st_size >= MMAP_FROM
        try:
            header, arrays, spans = _read_members(path, mmap)
        except MapFormatError:
            raise
        except MemoryError as err:
            raise MapFormatError(f'{path}: a member declares more data than fits in memory '
                                 f'(corrupted map file?) ({err})') from err
        except Exception as err:  # noqa: BLE001 - zip, npy header (tokenize), JSON, ...: all
            # mean the same to the caller; found by `fuzz` (an overwritten npy header raised
            # tokenize.TokenError, which no list of expected types had)
            raise MapFormatError(f'{path}: unreadable or truncated map file '
                                 f'({type(err).__name__}: {err})') from err
        if not isinstance(header, dict) or header.get('format') != FORMAT_NAME:
            raise MapFormatError(f'{path}: not an mpf_ros map (format {header.get("format")!r})'
                                 if isinstance(header, dict) else f'{path}: bad header')
        version = header.get('format_version')
        if version not in READABLE_VERSIONS:
            raise MapCompatibilityError(
                f'{path}: map format version {version}, this mpf_ros reads versions '
                f'{", ".join(map(str, READABLE_VERSIONS))}; rebuild the map with build-map')
        meta = header.get('arrays', {})
        if not isinstance(meta, dict):
            raise MapFormatError(f'{path}: bad header (arrays)')
        for k, info in meta.items():
            if k not in arrays:
                raise MapFormatError(f'{path}: member {k!r} is missing')
            a = arrays[k]
            if list(a.shape) != info['shape'] or str(a.dtype) != info['dtype']:
                raise MapFormatError(f'{path}: member {k!r} has shape {a.shape} {a.dtype}, '
                                     f'header says {info["shape"]} {info["dtype"]}')
            digest = _sha_span(path, spans[k]) if isinstance(a, np.memmap) else _sha(a)
            if digest != info['sha256']:
                raise MapFormatError(f'{path}: member {k!r} is corrupted (checksum mismatch)')
        unlisted = [k for k in arrays if k not in meta]
        if unlisted:
            raise MapFormatError(f'{path}: members {unlisted} are not in the header')
        try:
            codec = header.get('codec') or {k[5:]: 'raw' for k in arrays
                                            if k.startswith('desc_')}
            verification = None
            if 'verify_codes' in arrays:
                info = header.get('verification') or {}
                verification = Cells(arrays['verify_codes'], tuple(info['grid']),
                                     int(info['block']), arrays.get('verify_basis'))
            shapes = header.get('descriptor_shapes') or {}
            stored = {}
            for m, enc in codec.items():
                prefix = f'desc_{m}'
                members = {k[len(prefix) + 1:]: v for k, v in arrays.items()
                           if k.startswith(prefix + '_')}
                if prefix in arrays:
                    members[''] = arrays[prefix]
                shape = shapes.get(m) or members[''].shape
                stored[m] = StoredDescriptors(m, enc, members, tuple(shape))
                _check_members(path, stored[m])
            descriptors = DescriptorMap(stored)
            kind = 'compact' if any(e != 'raw' for e in codec.values()) else 'lossless'
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise MapFormatError(f'{path}: inconsistent header ({err})') from err
        try:
            store = cls(
                extractor=ExtractorConfig.from_dict(header['extractor']),
                network=dict(header.get('network', {})),
                descriptors=descriptors,
                names=list(header['names']), timestamps=arrays['timestamps'],
                positions=arrays.get('positions'),
                position_kind=header.get('position_kind', ''),
                source=header.get('source', ''), created=float(header.get('created', 0.0)),
                stats=dict(header.get('stats', {})),
                frame_size=tuple(int(v) for v in header['frame_size'])
                if header.get('frame_size') else None,
                yaw=arrays.get('yaw'),
                frame_ids=[str(f) for f in header['frame_ids']]
                if header.get('frame_ids') is not None else None,
                thumbnails=(arrays['thumbs_jpeg'], arrays['thumbs_offsets'])
                if 'thumbs_jpeg' in arrays and 'thumbs_offsets' in arrays else None,
                codec=kind, path=path, verification=verification,
                segments=Segments.from_list(len(header['names']), header['segments'])
                if header.get('segments') else None)
        except (KeyError, TypeError, ValueError) as err:
            raise MapFormatError(f'{path}: inconsistent header ({err})') from err
        store.content_id = hashlib.sha256(json.dumps(
            sorted((k, info['sha256']) for k, info in meta.items())).encode()).hexdigest()
        store.validate()
        return store


def _check_members(path: Path, held: StoredDescriptors) -> None:
    """The parts of one method's stored descriptors fit its shape (a forged header could
    otherwise declare shapes that decode out of bounds)."""
    n = held.shape[0]
    m = held.members
    need = {'raw': {''}, 'q4': {'q4', 'scale', 'levels'}, 'f16': {'f16'}, 'u8': {'u8'}}
    if held.encoding not in need or set(m) != need[held.encoding]:
        raise MapFormatError(f'{path}: {held.method}: encoding {held.encoding!r} with members '
                             f'{sorted(m)}')
    if held.encoding == 'q4':
        d = held.shape[1]
        if m['q4'].shape != (n, (d + 1) // 2) or m['scale'].shape != (n,) or \
                m['levels'].shape != (16,) or m['q4'].dtype != np.uint8:
            raise MapFormatError(f'{path}: {held.method}: 4-bit codes of shape '
                                 f'{m["q4"].shape} do not fit descriptors of shape {held.shape}')
    else:
        part = m[held.encoding if held.encoding != 'raw' else '']
        if tuple(part.shape) != held.shape:
            raise MapFormatError(f'{path}: {held.method}: stored shape {part.shape} is not '
                                 f'the declared {held.shape}')


#: Width of the stored thumbnails (pixels; the height follows the frame's aspect ratio) and
#: their JPEG quality: about 2-4 KB a template, for the debug image only.
THUMB_WIDTH, THUMB_QUALITY = 128, 80


def make_thumbnail(rgb: np.ndarray) -> bytes:
    import cv2
    h, w = rgb.shape[:2]
    th = max(8, int(round(THUMB_WIDTH * h / w)))
    small = cv2.resize(rgb, (THUMB_WIDTH, th), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode('.jpg', cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, THUMB_QUALITY])
    return buf.tobytes() if ok else b''


def pack_thumbnails(parts: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.zeros(len(parts) + 1, np.int64)
    offsets[1:] = np.cumsum([len(p) for p in parts])
    data = np.frombuffer(b''.join(parts), dtype=np.uint8).copy()
    return data, offsets


def header_of(path: Path) -> dict[str, Any]:
    """The JSON header of a map, without loading the descriptors (for ``info``-style tools)."""
    with zipfile.ZipFile(path) as zf:
        with zf.open('header.npy') as f:
            return json.loads(bytes(np.load(io.BytesIO(f.read()), allow_pickle=False)))

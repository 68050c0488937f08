"""``python -m mpf_ros fuzz``: hostile input against the image decoders, the localizer and the
map loader, counted.

Three campaigns, all deterministic for a given ``--seed``:

* **images**: random malformed sensor_msgs/Image and CompressedImage lookalikes (unknown and
  float encodings with NaN data, zero and huge sizes, short and padded steps, data too short or
  too long, other camera geometries, truncated and bit-flipped JPEG/PNG, decompression bombs,
  random bytes) mixed with valid frames in every supported encoding. Each goes through the same
  code the node runs (``image_to_rgb``/``compressed_to_rgb``, then ``Localizer.process``).
  Outcomes: *answered* (a match came out), *refused* (an ``MPFError`` naming the reason) or a
  *crash* (any other exception). Violations: a crash; an answer to a case built to be
  undecodable; a valid frame refused.
* **maps**: a saved map truncated at many offsets, with single bits flipped and with blocks
  overwritten at random offsets. ``TemplateStore.load`` must refuse it with ``MapFormatError``
  or load exactly the original content; a crash or a silently different map is a violation.
* **ros** (``--ros``): the image cases published to the real localizer node (raw, then
  compressed ones after a cleanup/configure on the topic's ``/compressed``), each stamped with its case
  number. Violations: the node dies, a /mpf/match answers a case that was refused offline (or
  misses one answered offline), ``frames_failed`` is not 0, or a kind of refusal is not named
  in the node's log.

Prints the counts per category and exits 1 on any violation. ``--json`` writes them.
"""

from __future__ import annotations

import json
import logging
import struct
import tempfile
import time
import zlib
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

from mpf_ros.core.errors import MPFError
from mpf_ros.ros.image_conversion import refusal_kind

log = logging.getLogger('mpf_ros')

ANSWER, REFUSE, EITHER = 'answer', 'refuse', 'either'


@dataclass
class Case:
    category: str
    compressed: bool
    fields: dict  # the message's fields (header excluded)
    expect: str   # ANSWER, REFUSE or EITHER

    def message(self) -> SimpleNamespace:
        return SimpleNamespace(**self.fields)


# -- image cases ----------------------------------------------------------------------------
_VALID = ('rgb8', 'bgr8', 'rgba8', 'bgra8', 'mono8', 'mono16', 'rgb16', 'bgr16', 'rgba16',
          'bgra16', 'bayer_rggb8', 'bayer_bggr8', 'bayer_gbrg16', 'bayer_grbg16')
_BAD_ENCODINGS = ('yuv422', 'nv12', 'uyvy', '8UC3', '16UC1', 'jpeg', '', ' ', 'rgb', 'rgb9',
                  'bayer_xxxx8', 'bayer_rggb12', 'ビデオ', 'bgr8 ' * 40)
_FLOAT_ENCODINGS = {'32FC1': ('<f4', 1), '32FC3': ('<f4', 3), '64FC1': ('<f8', 1)}


def _raw(rgb: np.ndarray, enc: str, rng: np.random.Generator, pad: int = 0,
         bigendian: bool = False) -> dict:
    """The fields of a valid Image of ``rgb`` in encoding ``enc`` (rows padded by ``pad``)."""
    h, w = rgb.shape[:2]
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    if enc.startswith('bayer_'):
        px = gray[:, :, None]
    elif enc.startswith('mono'):
        px = gray[:, :, None]
    else:
        px = rgb[:, :, ::-1] if enc.startswith('bgr') else rgb
        if enc[3] == 'a':
            px = np.concatenate([px, np.full((h, w, 1), 255, np.uint8)], axis=2)
    if enc.endswith('16'):
        px16 = px.astype(np.uint16) * 257
        data = px16.astype('>u2' if bigendian else '<u2').view(np.uint8).reshape(h, -1)
    else:
        data = px.reshape(h, -1)
    if pad:
        data = np.concatenate([data, rng.integers(0, 256, (h, pad), dtype=np.uint8)], axis=1)
    return {'height': h, 'width': w, 'encoding': enc, 'is_bigendian': int(bigendian),
            'step': data.shape[1], 'data': np.ascontiguousarray(data).tobytes()}


def _png_bomb(w: int, h: int) -> bytes:
    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack('>I', len(d)) + t + d + struct.pack('>I', zlib.crc32(t + d))
    ihdr = struct.pack('>IIBBBBB', w, h, 8, 2, 0, 0, 0)
    return b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', ihdr) + \
        chunk(b'IDAT', zlib.compress(b'\0' * 4096)) + chunk(b'IEND', b'')


def jpeg_with_size(jpeg: bytes, w: int, h: int) -> bytes:
    """``jpeg`` with its frame header rewritten to declare ``w`` x ``h``."""
    buf = bytearray(jpeg)
    i = 2
    while i + 9 < len(buf):
        marker, length = buf[i + 1], int.from_bytes(buf[i + 2:i + 4], 'big')
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            buf[i + 5:i + 7] = h.to_bytes(2, 'big')
            buf[i + 7:i + 9] = w.to_bytes(2, 'big')
            break
        i += 2 + length
    return bytes(buf)


def image_cases(frames: list[np.ndarray], n: int, seed: int = 0) -> list[Case]:
    """``n`` image cases drawn from ``frames`` (RGB uint8 of the map's camera geometry)."""
    rng = np.random.default_rng(seed)
    encoded = []
    for f in frames[:4]:
        encoded.append(('jpeg', cv2.imencode('.jpg', cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1]
                        .tobytes()))
        encoded.append(('png', cv2.imencode('.png', cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1]
                        .tobytes()))
    cases: list[Case] = []

    def frame() -> np.ndarray:
        return frames[int(rng.integers(len(frames)))]

    def valid_fields() -> dict:
        enc = _VALID[int(rng.integers(len(_VALID)))]
        pad = int(rng.choice([0, 0, 0, 1, 2, 7, 64]))
        if enc.endswith('16') and pad % 2:
            pad += 1
        return _raw(frame(), enc, rng, pad=pad, bigendian=bool(rng.integers(2)))

    makers = []

    def maker(fn):
        makers.append(fn)
        return fn

    @maker
    def valid():
        return Case('valid raw', False, valid_fields(), ANSWER)

    @maker
    def valid_rescaled():
        f = frame()
        s = float(rng.choice([0.5, 0.75, 1.5, 2.0]))
        g = cv2.resize(f, (int(round(f.shape[1] * s)), int(round(f.shape[0] * s))))
        return Case('valid raw, other resolution', False, _raw(g, 'rgb8', rng), ANSWER)

    @maker
    def bad_encoding():
        fields = valid_fields()
        fields['encoding'] = _BAD_ENCODINGS[int(rng.integers(len(_BAD_ENCODINGS)))]
        return Case('unsupported encoding', False, fields, REFUSE)

    @maker
    def float_nan():
        enc = list(_FLOAT_ENCODINGS)[int(rng.integers(len(_FLOAT_ENCODINGS)))]
        dt, ch = _FLOAT_ENCODINGS[enc]
        h, w = frame().shape[:2]
        a = rng.random((h, w, ch)).astype(dt)
        a.ravel()[rng.integers(0, a.size, max(1, a.size // 10))] = np.nan
        a.ravel()[rng.integers(0, a.size, 3)] = np.inf
        data = a.tobytes()
        return Case('float encoding with NaN', False,
                    {'height': h, 'width': w, 'encoding': enc, 'is_bigendian': 0,
                     'step': len(data) // h, 'data': data}, REFUSE)

    @maker
    def zero_size():
        fields = valid_fields()
        key = ['height', 'width'][int(rng.integers(2))]
        fields[key] = 0
        return Case('zero size', False, fields, REFUSE)

    @maker
    def huge_size():
        fields = valid_fields()
        fields['height'] = int(rng.choice([65536, 2 ** 20, 2 ** 31 - 1, 2 ** 32 - 1]))
        fields['width'] = int(rng.choice([fields['width'], 65536, 2 ** 32 - 1]))
        return Case('huge declared size', False, fields, REFUSE)

    @maker
    def short_step():
        enc = _VALID[int(rng.integers(len(_VALID)))]
        fields = _raw(frame(), enc, rng)  # unpadded: step is exactly one row
        row = fields['step']
        fields['step'] = int(rng.integers(0, row))
        if rng.integers(2):  # and the data cut to match the short step
            fields['data'] = fields['data'][:fields['step'] * fields['height']]
        return Case('step shorter than a row', False, fields, REFUSE)

    @maker
    def wrong_length():
        fields = valid_fields()
        data = fields['data']
        k = int(rng.choice([1, 2, 3, fields['step'], len(data) // 2, len(data)]))
        if rng.integers(2):
            fields['data'] = data[:max(0, len(data) - k)]
        else:
            fields['data'] = data + bytes(rng.integers(0, 256, k, dtype=np.uint8))
        return Case('data length wrong', False, fields, REFUSE)

    @maker
    def other_geometry():
        f = frame()
        h, w = f.shape[:2]
        g = cv2.resize(f, (w * 2, h)) if rng.integers(2) else cv2.resize(f, (w, h * 2))
        return Case('other camera geometry', False, _raw(g, 'rgb8', rng), REFUSE)

    @maker
    def tiny():
        f = frame()
        h, w = f.shape[:2]
        s = int(rng.integers(1, 4))
        g = cv2.resize(f, (max(1, w * s // h), s), interpolation=cv2.INTER_AREA)
        return Case('tiny frame', False, _raw(g, 'rgb8', rng), REFUSE)

    @maker
    def valid_compressed():
        fmt, data = encoded[int(rng.integers(len(encoded)))]
        label = fmt if rng.integers(3) else str(rng.choice(['', 'jpeg', 'png', 'bgr8; jpeg '
                                                            'compressed bgr8', 'tiff']))
        return Case('valid compressed', True, {'format': label, 'data': data}, ANSWER)

    @maker
    def truncated_compressed():
        fmt, data = encoded[int(rng.integers(len(encoded)))]
        cut = int(rng.integers(0, len(data) - 1))
        return Case(f'truncated {fmt}', True, {'format': fmt, 'data': data[:cut]}, REFUSE)

    @maker
    def flipped_compressed():
        fmt, data = encoded[int(rng.integers(len(encoded)))]
        buf = bytearray(data)
        for _ in range(int(rng.integers(1, 6))):
            i = int(rng.integers(len(buf)))
            buf[i] ^= 1 << int(rng.integers(8))
        # a flipped bit in entropy-coded data decodes to another (valid) picture
        return Case(f'bit-flipped {fmt}', True, {'format': fmt, 'data': bytes(buf)}, EITHER)

    @maker
    def random_bytes():
        n = int(rng.integers(0, 5000))
        head = [b'', b'\xff\xd8\xff', b'\x89PNG\r\n\x1a\n', b'GIF89a', b'BM'][int(rng.integers(5))]
        data = head + rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        return Case('random bytes', True, {'format': 'jpeg', 'data': data}, REFUSE)

    @maker
    def bomb():
        w, h = int(rng.choice([60000, 100000, 2 ** 31 - 1])), int(rng.choice([60000, 100000]))
        if rng.integers(2):
            data = _png_bomb(w, h)
            fmt = 'png'
        else:
            data = jpeg_with_size(encoded[0][1], min(w, 65535), min(h, 65535))
            fmt = 'jpeg'
        return Case('decompression bomb', True, {'format': fmt, 'data': data}, REFUSE)

    for i in range(n):
        case = makers[i % len(makers)]()
        if not case.compressed:
            case.fields.setdefault('is_bigendian', 0)
        cases.append(case)
    order = rng.permutation(n)
    return [cases[i] for i in order]


def _convert(case: Case):
    from mpf_ros.ros.image_conversion import compressed_to_rgb, image_to_rgb
    msg = case.message()
    return compressed_to_rgb(msg) if case.compressed else image_to_rgb(msg)


class quiet_native_stderr:
    """Silence what libpng/libjpeg print on standard error (file descriptor 2) for each
    corrupt file, which would bury the fuzzer's counts; Python's own errors are unaffected."""

    def __enter__(self):
        import os
        import sys
        sys.stderr.flush()
        self._saved = os.dup(2)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 2)
        os.close(null)
        return self

    def __exit__(self, *exc):
        import os
        os.dup2(self._saved, 2)
        os.close(self._saved)
        return False


def run_image_cases(cases: list[Case], localizer) -> list[dict]:
    """Each case through conversion and ``localizer.process``; one outcome dict per case."""
    outcomes = []
    for i, case in enumerate(cases):
        out = {'case': i, 'category': case.category, 'expect': case.expect,
               'compressed': case.compressed}
        try:
            rgb = _convert(case)
            if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
                raise AssertionError(f'conversion gave {rgb.dtype} {rgb.shape}')
            localizer.process(rgb)
            out['outcome'] = 'answered'
        except MPFError as err:
            out['outcome'], out['reason'] = 'refused', str(err)
        except Exception as err:  # noqa: BLE001 - what the fuzzer is looking for
            out['outcome'], out['reason'] = 'crash', f'{type(err).__name__}: {err}'
        out['violation'] = _violation(out)
        outcomes.append(out)
    return outcomes


def _violation(out: dict) -> str:
    if out['outcome'] == 'crash':
        return 'crash'
    if out['expect'] == REFUSE and out['outcome'] == 'answered':
        return 'answered an undecodable frame'
    if out['expect'] == ANSWER and out['outcome'] == 'refused':
        return 'refused a valid frame'
    return ''


# -- map cases ------------------------------------------------------------------------------
def _same_store(a, b) -> bool:
    if a.names != b.names or a.methods != b.methods or a.frame_size != b.frame_size:
        return False
    if a.extractor.to_dict() != b.extractor.to_dict() or a.network != b.network:
        return False
    if a.position_kind != b.position_kind or a.source != b.source or a.stats != b.stats:
        return False
    if not np.array_equal(a.timestamps, b.timestamps, equal_nan=True):
        return False
    if a.frame_ids != b.frame_ids or (a.yaw is None) != (b.yaw is None) or (
            a.yaw is not None and not np.array_equal(a.yaw, b.yaw, equal_nan=True)):
        return False
    if (a.thumbnails is None) != (b.thumbnails is None) or (
            a.thumbnails is not None and not all(np.array_equal(x, y) for x, y in
                                                 zip(a.thumbnails, b.thumbnails))):
        return False
    if (a.positions is None) != (b.positions is None) or (
            a.positions is not None and not np.array_equal(a.positions, b.positions,
                                                           equal_nan=True)):
        return False
    return all(np.array_equal(a.descriptors[m], b.descriptors[m]) for m in a.methods)


def map_cases(path: Path, n: int, seed: int = 0) -> list[dict]:
    """Truncations, bit flips and overwritten blocks of the map file at ``path``; one outcome
    dict per case."""
    from mpf_ros.core.map.store import TemplateStore
    rng = np.random.default_rng(seed)
    original = TemplateStore.load(path)
    data = Path(path).read_bytes()
    size = len(data)
    n_trunc = n // 3
    # truncations: evenly spread plus the ends of the file, where zip keeps its directory
    offsets = sorted(set(np.linspace(0, size - 1, max(n_trunc - 64, 1)).astype(int).tolist() +
                         list(range(max(0, size - 64), size))))
    outcomes = []
    with tempfile.TemporaryDirectory(prefix='mpf_fuzz_map_') as tmp:
        target = Path(tmp) / 'map.npz'

        def attempt(category: str, blob: bytes, where: int) -> None:
            target.write_bytes(blob)
            out = {'category': category, 'offset': where}
            try:
                store = TemplateStore.load(target)
                out['outcome'] = 'loaded identical' if _same_store(store, original) else \
                    'loaded different'
            except MPFError as err:
                out['outcome'], out['reason'] = 'refused', str(err)
            except Exception as err:  # noqa: BLE001
                out['outcome'], out['reason'] = 'crash', f'{type(err).__name__}: {err}'
            out['violation'] = out['outcome'] if out['outcome'] in ('crash', 'loaded different') \
                else ''
            outcomes.append(out)

        for off in offsets:
            attempt('truncated', data[:off], off)
        n_flip = (n - len(offsets)) // 2
        for _ in range(max(n_flip, 0)):
            i = int(rng.integers(size))
            buf = bytearray(data)
            buf[i] ^= 1 << int(rng.integers(8))
            attempt('bit flip', bytes(buf), i)
        for _ in range(max(n - len(offsets) - n_flip, 0)):
            i = int(rng.integers(size))
            k = int(rng.choice([1, 4, 64, 4096]))
            buf = bytearray(data)
            buf[i:i + k] = rng.integers(0, 256, len(buf[i:i + k]), dtype=np.uint8).tobytes()
            attempt('overwritten block', bytes(buf), i)
    return outcomes


# -- command --------------------------------------------------------------------------------
def _table(outcomes: list[dict]) -> dict:
    by = defaultdict(Counter)
    for o in outcomes:
        by[o['category']][o['outcome']] += 1
    return {k: dict(v) for k, v in sorted(by.items())}


def demo_map(methods: tuple[str, ...], work: Path, n: int = 30):
    """A small map of the demo route (and its query frames) for fuzzing."""
    import dataclasses
    from mpf_ros.core.config import ExtractorConfig
    from mpf_ros.core.eval.demo_route import make_demo_route
    from mpf_ros.core.describe.extractor import FeatureExtractor
    from mpf_ros.core.map.build import build_store
    route = make_demo_route(max(60, n))
    ex = FeatureExtractor(dataclasses.replace(ExtractorConfig(), methods=methods))
    store = build_store(route.reference[:n], ex, [f'ref{i:03d}' for i in range(n)],
                        positions=np.stack([np.arange(n, dtype=float), np.zeros(n)], 1),
                        position_kind='xy', source='fuzz')
    store.save(work / 'map.npz')
    return work / 'map.npz', route.query[:n], ex


def fuzz(n_images: int = 2000, n_maps: int = 600, seed: int = 0,
         methods: tuple[str, ...] = ('sad', 'hog', 'cnn', 'cnnd'), ros: bool = False,
         ros_cases: int = 200, work: Path | None = None) -> dict:
    from mpf_ros.core.config import engine_config_from_preset
    from mpf_ros.core.localizer import Localizer
    from mpf_ros.core.map.store import TemplateStore
    tmp = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix='mpf_fuzz_')
        work = Path(tmp.name)
    try:
        map_path, frames, ex = demo_map(methods, work)
        store = TemplateStore.load(map_path)
        loc = Localizer(store, engine_config_from_preset('robust', methods=','.join(methods)),
                        extractor=ex)
        t0 = time.perf_counter()
        cases = image_cases(frames, n_images, seed)
        with quiet_native_stderr():
            outcomes = run_image_cases(cases, loc)
        t_img = time.perf_counter() - t0
        t0 = time.perf_counter()
        maps = map_cases(map_path, n_maps, seed)
        t_map = time.perf_counter() - t0
        report = {
            'seed': seed, 'methods': list(methods),
            'images': {'cases': len(outcomes), 'seconds': round(t_img, 1),
                       'outcomes': dict(Counter(o['outcome'] for o in outcomes)),
                       'by_category': _table(outcomes),
                       'refusal_kinds': len({refusal_kind(o['reason']) for o in outcomes
                                             if o['outcome'] == 'refused'}),
                       'violations': [o for o in outcomes if o['violation']][:20],
                       'n_violations': sum(bool(o['violation']) for o in outcomes)},
            'maps': {'cases': len(maps), 'file_bytes': map_path.stat().st_size,
                     'seconds': round(t_map, 1),
                     'outcomes': dict(Counter(o['outcome'] for o in maps)),
                     'by_category': _table(maps),
                     'violations': [o for o in maps if o['violation']][:20],
                     'n_violations': sum(bool(o['violation']) for o in maps)},
        }
        if ros:
            sub = cases[:ros_cases]
            from mpf_ros.tools.fuzz_ros import run_ros
            report['ros'] = run_ros(sub, outcomes[:ros_cases], map_path, ','.join(methods))
            report['ros']['cases'] = len(sub)
        return report
    finally:
        if tmp is not None:
            tmp.cleanup()


def violations(report: dict) -> int:
    return report['images']['n_violations'] + report['maps']['n_violations'] + \
        len(report.get('ros', {}).get('violations', []))


def add_arguments(p) -> None:
    p.add_argument('--cases', type=int, default=5000, help='image cases (default 5000)')
    p.add_argument('--map-cases', type=int, default=2000,
                   help='truncated / bit-flipped / overwritten map files (default 2000)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--methods', default='sad,hog,cnn,cnnd')
    p.add_argument('--ros', action='store_true',
                   help='also publish the first --ros-cases image cases to the real node')
    p.add_argument('--ros-cases', type=int, default=400)
    p.add_argument('--json', type=Path, help='write the full report here')


def main(args) -> int:
    from mpf_ros.core.config import ALL_METHODS
    from mpf_ros.core.errors import ConfigError
    methods = tuple(m.strip() for m in args.methods.split(',') if m.strip())
    bad = [m for m in methods if m not in ALL_METHODS]
    if bad or not methods:
        raise ConfigError(f'--methods: expected a subset of {",".join(ALL_METHODS)}, got '
                          f'{args.methods!r}')
    for name in ('cases', 'map_cases', 'ros_cases'):
        if getattr(args, name) < 0:
            raise ConfigError(f'--{name.replace("_", "-")}: expected >= 0, got '
                              f'{getattr(args, name)}')
    report = fuzz(args.cases, args.map_cases, args.seed, methods, args.ros, args.ros_cases)
    img, maps = report['images'], report['maps']
    print(f'images: {img["cases"]} cases in {img["seconds"]} s: {img["outcomes"]}, '
          f'{img["refusal_kinds"]} kinds of refusal, {img["n_violations"]} violations')
    for cat, counts in img['by_category'].items():
        print(f'  {cat:32s} {counts}')
    print(f'maps: {maps["cases"]} cases on a {maps["file_bytes"]}-byte map in '
          f'{maps["seconds"]} s: {maps["outcomes"]}, {maps["n_violations"]} violations')
    for cat, counts in maps['by_category'].items():
        print(f'  {cat:32s} {counts}')
    for v in img['violations'] + maps['violations']:
        print(f'  VIOLATION {v}')
    if 'ros' in report:
        r = report['ros']
        for phase, p in r['phases'].items():
            print(f'ros ({phase}): {p["sent"]} sent, {p["answered_by_node"]} answered by the '
                  f'node, {p["answered_offline"]} offline; node: '
                  f'{ {k: p["node_stats"].get(k) for k in ("frames_received", "frames_processed", "frames_rejected", "frames_failed", "frames_lost")} }')
        print(f'ros: node alive at the end: {r["node_alive_at_end"]}; {r["refusal_kinds"]} '
              f'kinds of refusal, {len(r["refusal_kinds_not_logged"])} not in the log, '
              f'{r["log_lines_skipped_frame"]} "skipped frame" log lines; violations: '
              f'{r["violations"] or "none"}')
    if args.json:
        args.json.write_text(json.dumps(report, indent=1, default=str))
    n = violations(report)
    print(f'summary: {n} violations')
    return 1 if n else 0

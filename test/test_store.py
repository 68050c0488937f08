"""Template store: round trip, atomic writes and every corruption / incompatibility case."""

import dataclasses
import json
import time
import zipfile

import numpy as np
import pytest

from mpf_ros.core.config import ExtractorConfig
from mpf_ros.core.errors import MapCompatibilityError, MapFormatError
from mpf_ros.core.map.store import TemplateStore


def _store(n=12, channels=16):
    rng = np.random.default_rng(0)
    return TemplateStore(
        extractor=ExtractorConfig(),
        network={'identity': 'efficientnet-lite0/block10', 'weights_sha256': 'ab' * 32,
                 'channels': channels, 'grid': [14, 14]},
        descriptors={
            'sad': rng.integers(0, 256, (n, 2048), dtype=np.uint8),
            'hog': rng.random((n, 6156), dtype=np.float32),
            'cnn': rng.random((n, 5 * channels), dtype=np.float32),
            'cnnd': rng.integers(0, 14, (n, channels, 2)).astype(np.int16)},
        names=[f'img{i}.png' for i in range(n)], timestamps=np.arange(n) * 0.5,
        positions=rng.random((n, 2)), position_kind='xy', source='unit test')


def test_round_trip(tmp_path):
    s = _store()
    s.save(tmp_path / 'map.npz')
    t = TemplateStore.load(tmp_path / 'map.npz')
    assert t.names == s.names and t.methods == s.methods and t.network == s.network
    for m in s.descriptors:
        np.testing.assert_array_equal(t.descriptors[m], s.descriptors[m])
    np.testing.assert_array_equal(t.positions, s.positions)
    assert t.extractor == s.extractor
    assert list(tmp_path.iterdir()) == [tmp_path / 'map.npz']  # no temp file left


def test_truncated_file_is_refused(tmp_path):
    p = tmp_path / 'map.npz'
    _store().save(p)
    data = p.read_bytes()
    for cut in (10, len(data) // 2, len(data) - 30):
        p.write_bytes(data[:cut])
        with pytest.raises(MapFormatError, match='truncated|unreadable|missing|corrupt'):
            TemplateStore.load(p)


def test_flipped_byte_is_detected(tmp_path):
    p = tmp_path / 'map.npz'
    _store().save(p)
    data = bytearray(p.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside a descriptor member
    p.write_bytes(bytes(data))
    with pytest.raises(MapFormatError):
        TemplateStore.load(p)


def test_not_a_map_and_missing_file(tmp_path):
    with pytest.raises(MapFormatError, match='does not exist'):
        TemplateStore.load(tmp_path / 'nope.npz')
    p = tmp_path / 'other.npz'
    np.savez(p, x=np.zeros(3))
    with pytest.raises(MapFormatError, match='no header'):
        TemplateStore.load(p)
    p.write_text('hello')
    with pytest.raises(MapFormatError):
        TemplateStore.load(p)


def test_other_format_version_is_refused(tmp_path):
    p = tmp_path / 'map.npz'
    _store().save(p)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(bytes(arrays['header']))
    header['format_version'] = 99
    arrays['header'] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez(p, **arrays)
    with pytest.raises(MapCompatibilityError, match='version 99'):
        TemplateStore.load(p)


def test_incompatible_query_configuration_is_refused():
    s = _store()
    net = dict(s.network)
    s.check_compatible(s.extractor, net, ('sad', 'cnn'))
    with pytest.raises(MapCompatibilityError, match='weights_sha256'):
        s.check_compatible(s.extractor, dict(net, weights_sha256='cd' * 32), ('cnn',))
    other = dataclasses.replace(s.extractor, hog=dataclasses.replace(s.extractor.hog, cell=16))
    with pytest.raises(MapCompatibilityError, match='hog'):
        s.check_compatible(other, net, ('hog',))
    s.check_compatible(other, net, ('sad',))  # HOG settings do not matter for SAD alone
    s.descriptors.pop('hog')
    with pytest.raises(MapCompatibilityError, match='requested'):
        s.check_compatible(s.extractor, net, ('hog',))


def test_inconsistent_shapes_are_refused(tmp_path):
    s = _store()
    s.descriptors['sad'] = s.descriptors['sad'][:, :100]
    with pytest.raises(MapFormatError, match='sad'):
        s.save(tmp_path / 'bad.npz')
    assert not list(tmp_path.iterdir())


def test_failed_save_keeps_previous_map(tmp_path, monkeypatch):
    p = tmp_path / 'map.npz'
    _store().save(p)
    before = p.read_bytes()

    def boom(*a, **k):
        raise OSError('disk full')
    monkeypatch.setattr(np.lib.format, 'write_array', boom)  # fails mid-write
    with pytest.raises(OSError):
        _store(n=5).save(p)
    assert p.read_bytes() == before
    assert list(tmp_path.iterdir()) == [p]
    with zipfile.ZipFile(p) as zf:
        assert zf.testzip() is None


def test_frame_geometry_is_recorded_and_checked(tmp_path):
    from mpf_ros.core.errors import ImageError
    s = dataclasses.replace(_store(), frame_size=(960, 540))
    s.save(tmp_path / 'map.npz')
    t = TemplateStore.load(tmp_path / 'map.npz')
    assert t.frame_size == (960, 540)
    t.check_frame(640, 360)   # same camera, another resolution: fine
    t.check_frame(960, 520)   # a few rows cropped: within 5 %
    with pytest.raises(ImageError, match=r'640x480 .*960x540'):
        t.check_frame(640, 480)  # 4:3 against the map's 16:9
    with pytest.raises(MapCompatibilityError, match='query traverse'):
        t.check_compatible(t.extractor, t.network, ['sad'], frame_size=(480, 640))  # rotated
    # maps written before the field existed load without it and are not checked
    dataclasses.replace(s, frame_size=None).save(tmp_path / 'old.npz')
    old = TemplateStore.load(tmp_path / 'old.npz')
    assert old.frame_size is None
    old.check_frame(640, 480)


def test_a_map_needs_one_camera_geometry(extractor_sad_only):
    from mpf_ros.core.map.build import build_store
    frames = [np.full((120, 160, 3), 100, np.uint8), np.full((90, 120, 3), 120, np.uint8),
              np.full((120, 240, 3), 80, np.uint8)]
    with pytest.raises(MapFormatError, match=r'c\.png is 240x120 .*160x120'):
        build_store(frames, extractor_sad_only, ['a.png', 'b.png', 'c.png'])
    store = build_store(frames[:2], extractor_sad_only, ['a.png', 'b.png'])
    assert store.frame_size == (160, 120)


@pytest.fixture(scope='module')
def extractor_sad_only():
    from mpf_ros.core.describe.extractor import FeatureExtractor
    return FeatureExtractor(ExtractorConfig(methods='sad'))


def test_same_content_gives_the_same_bytes(tmp_path, monkeypatch):
    """Reproducible maps: zip members are dated 1980-01-01 and SOURCE_DATE_EPOCH sets the
    creation time, so two builds of the same input are byte-identical."""
    monkeypatch.setenv('SOURCE_DATE_EPOCH', '1700000000')
    a, b = _store(), _store()
    assert a.created == 1_700_000_000.0
    a.save(tmp_path / 'a.npz')
    time.sleep(1.1)
    b.save(tmp_path / 'b.npz')
    assert (tmp_path / 'a.npz').read_bytes() == (tmp_path / 'b.npz').read_bytes()
    loaded = TemplateStore.load(tmp_path / 'a.npz')
    assert np.array_equal(loaded.descriptors['sad'], a.descriptors['sad'])
    monkeypatch.setenv('SOURCE_DATE_EPOCH', 'yesterday')
    with pytest.raises(MapFormatError, match='SOURCE_DATE_EPOCH'):
        _store()


def test_a_corrupted_npy_header_is_a_format_error(tmp_path):
    """Found by `fuzz`: an overwritten .npy header made numpy's header parser raise
    tokenize.TokenError, which escaped the loader."""
    p = tmp_path / 'map.npz'
    _store().save(p)
    data = bytearray(p.read_bytes())
    i = data.index(b"{'descr'")
    j = data.index(b'}', i)
    data[j:j + 1] = b'('   # an unterminated bracket in the header's Python literal
    p.write_bytes(bytes(data))
    with pytest.raises(MapFormatError, match='CRC mismatch'):  # read: the zip CRC first
        TemplateStore.load(p)
    with pytest.raises(MapFormatError, match='unreadable or truncated map file'):
        TemplateStore.load(p, mmap=True)  # mapped: the header parser, wrapped


# --- compact maps, memory-mapped loading, version 1 maps ----------------------------------

def _cosine(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return 1.0 - a @ b.T


def test_compact_map_is_small_and_near_lossless(tmp_path, demo_stores):
    ref, query = demo_stores
    ref.save(tmp_path / 'c.npz', codec='compact')
    ref.save(tmp_path / 'l.npz', codec='lossless')
    c, lossless = TemplateStore.load(tmp_path / 'c.npz'), TemplateStore.load(tmp_path / 'l.npz')
    n = ref.n_templates
    # the descriptors within 8 KB a template, the verification cells beside them: 196 cells
    # of 64 int8 dimensions (12 544 bytes) and the basis (112 x 64 float32, over n)
    cells = c.verification
    assert cells is not None and cells.codes.shape == (n, 196, 64)
    assert cells.nbytes_per_image == 196 * 64 + 112 * 64 * 4 / n
    np.testing.assert_array_equal(cells.codes, ref.verification.codes)
    np.testing.assert_array_equal(cells.basis, ref.verification.basis)
    assert ((tmp_path / 'c.npz').stat().st_size - cells.nbytes_per_image * n) / n <= 8192
    assert (tmp_path / 'l.npz').stat().st_size / n > 30000
    assert c.codec == 'compact' and lossless.codec == 'lossless'
    for m in ('sad', 'cnnd'):  # stored exactly
        np.testing.assert_array_equal(c.descriptors[m], ref.descriptors[m])
        np.testing.assert_array_equal(lossless.descriptors[m], ref.descriptors[m])
    np.testing.assert_array_equal(lossless.descriptors['hog'], ref.descriptors['hog'])
    q = query.descriptors['hog'].astype(np.float64)
    exact = _cosine(q, ref.descriptors['hog'].astype(np.float64))
    approx = _cosine(q, c.descriptors['hog'].astype(np.float64))
    assert np.abs(approx - exact).mean() < 2e-3 < exact.std()
    assert np.mean(approx.argmin(axis=1) == exact.argmin(axis=1)) >= 0.9
    np.testing.assert_allclose(c.descriptors['cnn'], ref.descriptors['cnn'], rtol=2e-3,
                               atol=2e-3 * float(np.abs(ref.descriptors['cnn']).max()))
    # saving a loaded compact map keeps its bytes (no second quantisation)
    c.save(tmp_path / 'c2.npz')
    assert (tmp_path / 'c2.npz').read_bytes() == (tmp_path / 'c.npz').read_bytes()


def test_map_loads_memory_mapped_and_aligned(tmp_path):
    s = _store(n=40)
    s.save(tmp_path / 'map.npz', codec='compact')
    t = TemplateStore.load(tmp_path / 'map.npz', mmap=True)
    for m in t.methods:
        for part in t.stored(m).members.values():
            assert isinstance(part, np.memmap) and part.ctypes.data % 64 == 0
    rows = t.stored('hog').rows(np.array([3, 17, 5]))
    np.testing.assert_array_equal(rows, t.descriptors['hog'][[3, 17, 5]])
    u = TemplateStore.load(tmp_path / 'map.npz')  # small: read into memory by default
    assert not any(isinstance(p, np.memmap) for p in u.stored('hog').members.values())
    np.testing.assert_array_equal(u.descriptors['hog'], t.descriptors['hog'])


def test_flipped_byte_in_a_compact_map_is_detected(tmp_path):
    p = tmp_path / 'map.npz'
    _store(n=40).save(p, codec='compact')
    data = p.read_bytes()
    for where in (len(data) // 4, len(data) // 2):
        bad = bytearray(data)
        bad[where] ^= 0x10
        p.write_bytes(bytes(bad))
        for mmap in (True, False):
            with pytest.raises(MapFormatError):
                TemplateStore.load(p, mmap=mmap)


def test_version_1_maps_still_load(tmp_path):
    """A map as the previous release wrote it (format 1: raw members, no codec)."""
    s = _store()
    p = tmp_path / 'v1.npz'
    s.save(p, codec='lossless')
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(bytes(arrays['header']))
    header['format_version'] = 1
    del header['codec'], header['descriptor_shapes']
    arrays['header'] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez(p, **arrays)  # numpy's own writer: unaligned members
    t = TemplateStore.load(p)
    for m in s.descriptors:
        np.testing.assert_array_equal(t.descriptors[m], s.descriptors[m])
    assert t.codec == 'lossless'


def test_unknown_codec_is_refused(tmp_path):
    with pytest.raises(MapFormatError, match='codec'):
        _store().save(tmp_path / 'm.npz', codec='zip')


def test_damaged_compact_maps_are_refused_memory_mapped_too(tmp_path):
    """The memory-mapped loader refuses what the reading one refuses (truncations anywhere,
    flipped bits, overwritten blocks): never a crash, never a different map."""
    p = tmp_path / 'map.npz'
    _store(n=30).save(p, codec='compact')
    data = p.read_bytes()
    original = TemplateStore.load(p, mmap=True)
    rng = np.random.default_rng(0)
    cases = [data[:int(c)] for c in np.linspace(0, len(data) - 1, 40)]
    for _ in range(40):
        bad = bytearray(data)
        i = int(rng.integers(len(bad)))
        bad[i:i + 8] = rng.integers(0, 256, len(bad[i:i + 8]), dtype=np.uint8).tobytes()
        cases.append(bytes(bad))
    target = tmp_path / 'bad.npz'
    for blob in cases:
        target.unlink(missing_ok=True)
        target.write_bytes(blob)
        try:
            t = TemplateStore.load(target, mmap=True)
        except MapFormatError:
            continue
        except MapCompatibilityError:
            continue
        for m in original.methods:  # loaded: then it is the same map
            np.testing.assert_array_equal(t.descriptors[m], original.descriptors[m])

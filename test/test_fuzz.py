"""Hostile input, bounded: the fuzzer's image and map campaigns (no ROS needed), the decoders'
contracts it relies on, and proof that the fuzzer reports what it is there to find."""

from __future__ import annotations

import struct
import zlib
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from mpf_ros.core.errors import ImageError, MPFError
from mpf_ros.ros.image_conversion import MAX_PIXELS, compressed_to_rgb, image_to_rgb, \
    refusal_kind
from mpf_ros.tools import fuzz


@pytest.fixture(scope='module')
def report():
    return fuzz.fuzz(n_images=1400, n_maps=300, seed=1, methods=('sad', 'hog'))


def test_fuzzed_images_and_maps_give_no_crash_and_no_answer_to_an_undecodable_frame(report):
    img, maps = report['images'], report['maps']
    assert img['cases'] == 1400 and maps['cases'] == 300
    assert img['n_violations'] == 0, img['violations']
    assert maps['n_violations'] == 0, maps['violations']
    cats = img['by_category']
    # every campaign ran, valid frames were answered, hostile ones refused
    for name in ('unsupported encoding', 'float encoding with NaN', 'huge declared size',
                 'step shorter than a row', 'data length wrong', 'decompression bomb',
                 'truncated jpeg', 'truncated png', 'random bytes', 'other camera geometry'):
        assert cats[name].get('refused', 0) > 0 and 'answered' not in cats[name], (name, cats)
    for name in ('valid raw', 'valid raw, other resolution', 'valid compressed'):
        assert cats[name] == {'answered': cats[name]['answered']}, (name, cats)
    assert 'crash' not in img['outcomes'] and img['refusal_kinds'] >= 15
    assert set(maps['by_category']) == {'truncated', 'bit flip', 'overwritten block'}
    assert 'crash' not in maps['outcomes'] and 'loaded different' not in maps['outcomes']


def test_the_fuzzer_reports_a_decoder_that_answers_garbage(monkeypatch):
    """A decoder that returns a picture for anything must show up as violations."""
    monkeypatch.setattr(fuzz, '_convert', lambda case: np.zeros((120, 160, 3), np.uint8))
    rep = fuzz.fuzz(n_images=120, n_maps=0, seed=2, methods=('sad',))
    assert rep['images']['n_violations'] > 30
    assert {v['violation'] for v in rep['images']['violations']} == \
        {'answered an undecodable frame'}


def test_the_fuzzer_reports_a_map_loader_that_accepts_corruption(monkeypatch, tmp_path):
    from mpf_ros.core.map.store import TemplateStore
    path, _, _ = fuzz.demo_map(('sad',), tmp_path, n=12)
    good = TemplateStore.load(path)
    real_load = TemplateStore.load.__func__

    def lenient(cls, p):
        try:
            return real_load(cls, p)
        except MPFError:  # "recover" by returning something else: silently wrong
            bad = good.subset(slice(None))
            bad.descriptors['sad'][0, 0] ^= 1
            return bad
    monkeypatch.setattr(TemplateStore, 'load', classmethod(lenient))
    outcomes = fuzz.map_cases(path, 60, seed=3)
    assert sum(o['violation'] == 'loaded different' for o in outcomes) > 30


def test_decompression_bombs_are_refused_before_decoding():
    def chunk(t, d):
        return struct.pack('>I', len(d)) + t + d + struct.pack('>I', zlib.crc32(t + d))
    png = b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', struct.pack('>IIBBBBB', 20000, 20000, 8, 2,
                                                                   0, 0, 0)) + \
        chunk(b'IDAT', zlib.compress(b'\0' * 100)) + chunk(b'IEND', b'')
    with pytest.raises(ImageError, match='400 MP is larger than the 50 MP'):
        compressed_to_rgb(SimpleNamespace(format='png', data=png))
    frame = np.full((60, 80, 3), 120, np.uint8)
    jpeg = fuzz.jpeg_with_size(cv2.imencode('.jpg', frame)[1].tobytes(), 65000, 65000)
    with pytest.raises(ImageError, match='larger than'):
        compressed_to_rgb(SimpleNamespace(format='jpeg', data=jpeg))
    big = SimpleNamespace(height=10000, width=10000, encoding='mono8', is_bigendian=0,
                          step=10000, data=b'')
    with pytest.raises(ImageError, match='larger than'):
        image_to_rgb(big)
    assert MAX_PIXELS == 50_000_000


def test_compressed_data_is_recognised_by_its_signature_not_its_format_string():
    frame = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    png = cv2.imencode('.png', frame)[1].tobytes()
    out = compressed_to_rgb(SimpleNamespace(format='jpeg', data=png))  # mislabelled, lossless
    assert np.array_equal(out, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    with pytest.raises(ImageError, match='expected JPEG or PNG, got 6 bytes starting with '
                                         '474946383961'):
        compressed_to_rgb(SimpleNamespace(format='gif', data=b'GIF89a'))
    jpeg = cv2.imencode('.jpg', frame)[1].tobytes()
    for cut in (3, 50, len(jpeg) // 2, len(jpeg) - 2):
        with pytest.raises(ImageError):
            compressed_to_rgb(SimpleNamespace(format='jpeg', data=jpeg[:cut]))


def test_refusal_kinds_mask_sizes_and_hex_dumps():
    a = refusal_kind('unsupported compressed data (format \'jpeg\'): expected JPEG or PNG, got '
                     '1806 bytes starting with 424d6433d887ac02')
    b = refusal_kind('unsupported compressed data (format \'jpeg\'): expected JPEG or PNG, got '
                     '12 bytes starting with f6f9cb635468fc04')
    assert a == b
    assert refusal_kind('data length 10 does not match height x step = 2 x 3 = 6') != a


def test_soak_map_check_finds_a_match_from_the_old_map():
    from mpf_ros.tools.soak import check_maps
    names = {'A': {'A/0', 'A/1'}, 'B': {'B/0'}}
    sizes = {'A': 2, 'B': 1}
    sent = {1: (0.0, 1, True), 2: (0.1, 2, True), 3: (0.2, 2, False)}
    epochs = {1: 'A', 2: 'B'}
    ok = [(0, 1, 'A/1', 1, True), (0, 2, 'B/0', 0, True), (0, 3, 'A/0', 0, True)]
    assert check_maps(ok, sent, epochs, names, sizes) == []
    bad = [(0, 2, 'A/0', 0, True), (0, 1, 'A/1', 5, True), (0, 9, 'A/0', 0, False)]
    found = check_maps(bad, sent, epochs, names, sizes)
    assert len(found) == 3 and 'another map' in found[0]


def test_soak_map_check_with_shared_names_checks_the_index_range_only():
    from mpf_ros.tools.soak import check_maps
    names = {'A': {'0.png', '1.png', '2.png'}, 'B': {'0.png', '1.png'}}
    sizes = {'A': 3, 'B': 2}
    sent = {1: (0.0, 1, True), 2: (0.1, 2, True)}
    epochs = {1: 'A', 2: 'B'}
    assert check_maps([(0, 1, '2.png', 2, True), (0, 2, '1.png', 1, True)], sent, epochs, names,
                      sizes) == []
    found = check_maps([(0, 2, '2.png', 2, True)], sent, epochs, names, sizes)
    assert len(found) == 1 and 'another map' in found[0]  # a name only the old map has
    found = check_maps([(0, 2, '1.png', 2, True)], sent, epochs, names, sizes)
    assert len(found) == 1 and 'outside their map' in found[0]  # shared name, index beyond B

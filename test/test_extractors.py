"""Each extractor's shapes and a known case; the distance functions against brute force."""

import numpy as np
import pytest
from skimage.feature import hog as skimage_hog

from mpf_ros.core.config import ExtractorConfig, HOGConfig
from mpf_ros.core.errors import ImageError
from mpf_ros.core.describe.cnn import (CNNDMatcher, CNNMatcher, argmax_coordinates,
                                      pooled_max)
from mpf_ros.core.describe.hog import HOGMatcher, hog_descriptor
from mpf_ros.core.describe.sad import SADMatcher, patch_normalise


def test_patch_normalisation_stretches_each_patch():
    grey = np.zeros((32, 64), np.uint8)
    grey[:8, :8] = np.arange(64).reshape(8, 8) + 100  # 100..163 -> 0..255
    out = patch_normalise(grey, 8)
    assert out[0, 0] == 0 and out[7, 7] == 255
    assert np.all(out[8:, 8:] == 128)  # flat patches become mid-grey


def test_hog_matches_scikit_image():
    rng = np.random.default_rng(0)
    import cv2
    img = cv2.GaussianBlur(rng.integers(0, 256, (320, 640)).astype(np.uint8), (5, 5), 2)
    ours = hog_descriptor(img, HOGConfig())
    ref = skimage_hog(img.astype(np.float32) / 255, orientations=9, pixels_per_cell=(32, 32),
                      cells_per_block=(2, 2), block_norm='L2-Hys')
    assert ours.shape == (6156,) and HOGConfig().length == 6156
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def _dataset_greys(per_folder: int = 6):
    """A few frames of every development traverse, grey at HOG's 640 x 320 (as the
    extractor makes them)."""
    from conftest import dataset_frames
    from mpf_ros.core.config import ExtractorConfig
    from mpf_ros.core.describe.imageops import resize, to_grey
    cfg = ExtractorConfig()
    for f, rgb in dataset_frames(per_folder):
        yield f, resize(to_grey(rgb), cfg.hog.width, cfg.hog.height, cfg.resize)


def test_hog_by_table_is_the_formula_within_one_rounding():
    """uint8 frames take the lookup-table gradients; the formula on the same intensities
    (divided by 255 first, as before) puts every pixel in the same orientation bin, and its
    magnitude within the roundings of dividing the two pixels by 255 (each at most 2^-25 of
    an intensity <= 1: 6e-8) and of the square root; the descriptors then differ by at most 1e-5
    (1.8e-6 seen, on a Corridor frame)."""
    from mpf_ros.core.describe.hog import gradients_by_formula, gradients_by_table
    worst, n = 0.0, 0
    for path, grey in _dataset_greys():
        assert grey.dtype == np.uint8
        scaled = grey.astype(np.float32) * np.float32(1 / 255)
        mag_t, bins_t = gradients_by_table(grey, 9)
        mag_f, bins_f = gradients_by_formula(scaled, 9)
        moving = mag_f > 0
        assert np.array_equal(bins_t[moving], bins_f[moving]), path
        np.testing.assert_allclose(mag_t, mag_f, rtol=1e-6, atol=2e-7)
        d = np.abs(hog_descriptor(grey, HOGConfig()) - hog_descriptor(scaled, HOGConfig()))
        worst = max(worst, float(d.max()))
        n += 1
    assert n >= 30 and 0 < worst <= 1e-5  # two different computations, one descriptor


def test_cnn_pooling_with_odd_side_overlaps_middle():
    f = np.zeros((2, 3, 3), np.float32)
    f[0, 1, 1] = 5.0  # the centre belongs to all four quadrants
    f[1, 0, 2] = 2.0  # top-right only
    v = pooled_max(f).reshape(2, 5)
    assert v[0].tolist() == [5, 5, 5, 5, 5]
    assert v[1].tolist() == [2, 0, 2, 0, 0]
    assert argmax_coordinates(f).tolist() == [[1, 1], [0, 2]]


def test_cnnd_distance_is_mean_euclidean():
    rng = np.random.default_rng(1)
    t = rng.integers(0, 14, (50, 112, 2)).astype(np.int16)
    q = rng.integers(0, 14, (112, 2)).astype(np.int16)
    d = CNNDMatcher(t, (14, 14)).distances(q)
    brute = np.hypot(*(t.astype(float) - q).transpose(2, 0, 1)).mean(axis=1)
    np.testing.assert_allclose(d, brute, rtol=1e-6)


def test_sad_matcher_is_exact_mean_absolute_difference():
    rng = np.random.default_rng(2)
    t = rng.integers(0, 256, (1300, 2048), dtype=np.uint8)  # spans several chunks
    q = rng.integers(0, 256, 2048, dtype=np.uint8)
    brute = np.abs(t.astype(int) - q.astype(int)).mean(axis=1)
    np.testing.assert_array_equal(SADMatcher(t).distances(q), brute)


def test_hog_int8_close_to_float32_and_same_ranking():
    rng = np.random.default_rng(3)
    t = rng.random((300, 6156), dtype=np.float32) * 0.2
    q = t[17] + rng.random(6156, dtype=np.float32) * 0.02
    exact = HOGMatcher(t, 'float32').distances(q)
    fast = HOGMatcher(t, 'int8').distances(q)
    assert np.abs(exact - fast).max() < 1e-3
    assert np.argmin(exact) == np.argmin(fast) == 17


def test_cnn_first_query_frame_is_flat_then_informative():
    rng = np.random.default_rng(4)
    t = rng.random((40, 560)).astype(np.float32)
    m = CNNMatcher(t)
    d0 = m.distances(t[3])
    assert np.all(np.isfinite(d0)) and np.ptp(d0) == 0  # all zeros after standardisation
    for i in range(4, 12):
        d = m.distances(t[i] + 0.01 * rng.random(560))
    assert np.argmin(d) == 11


def test_extractor_shapes(extractor):
    rgb = (np.random.default_rng(5).random((480, 640, 3)) * 255).astype(np.uint8)
    d = extractor.extract(rgb)
    assert d['sad'].shape == (2048,) and d['sad'].dtype == np.uint8
    assert d['hog'].shape == (6156,) and d['hog'].dtype == np.float32
    c = extractor.backbone.channels
    assert d['cnn'].shape == (5 * c,) and d['cnnd'].shape == (c, 2)
    assert extractor.network_identity()['identity'] == 'efficientnet-lite0/block12'
    assert len(extractor.network_identity()['weights_sha256']) == 64


def test_extractor_rejects_bad_frames(extractor):
    with pytest.raises(ImageError, match='uint8'):
        extractor.extract(np.zeros((48, 64, 3), np.float32))
    with pytest.raises(ImageError, match=r'\(H, W, 3\)'):
        extractor.extract(np.zeros((48, 64, 4), np.uint8))
    with pytest.raises(ImageError, match='at least 8x8'):
        extractor.extract(np.zeros((4, 64, 3), np.uint8))


def test_torchscript_backbone(tmp_path):
    import torch
    from mpf_ros.core.describe.backbones import load_backbone
    from mpf_ros.core.config import CNNConfig

    class Tiny(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 8, 3, stride=4)

        def forward(self, x):
            return torch.relu(self.conv(x))

    path = tmp_path / 'tiny.pt'
    torch.jit.script(Tiny()).save(str(path))
    bb = load_backbone(CNNConfig(backbone='torchscript', model_path=str(path)))
    fmap = bb.feature_map(np.zeros((100, 120, 3), np.uint8))
    assert fmap.shape == (8, bb.grid[0], bb.grid[1]) and bb.identity == 'torchscript/tiny.pt'


def test_config_validation_messages():
    from mpf_ros.core.config import EngineConfig
    from mpf_ros.core.errors import ConfigError
    with pytest.raises(ConfigError, match='unknown method'):
        ExtractorConfig(methods='sad,sift')
    with pytest.raises(ConfigError, match='s_min'):
        EngineConfig(s_min=30, s_max=20)
    with pytest.raises(ConfigError, match='fusion'):
        EngineConfig(fusion='best')

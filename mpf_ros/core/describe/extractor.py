"""One frame in, the descriptors of every configured method out."""

from __future__ import annotations

from typing import Any

import numpy as np

from mpf_ros.core.describe.backbones import Backbone, load_backbone
from mpf_ros.core.config import ExtractorConfig
from mpf_ros.core.describe.imageops import check_rgb, resize, to_grey
from mpf_ros.core.describe.cnn import argmax_coordinates, pooled_max
from mpf_ros.core.describe.hog import hog_descriptor
from mpf_ros.core.describe.sad import sad_descriptor
from mpf_ros.core.describe.cells import unit_cells

Descriptors = dict[str, np.ndarray]


class FeatureExtractor:
    """Computes SAD, HOG, CNN and CNN-D descriptors of RGB frames.

    The CNN methods share one forward pass. ``backbone`` may be passed in to share a loaded
    network between extractors.
    """

    def __init__(self, config: ExtractorConfig, backbone: Backbone | None = None) -> None:
        self.config = config
        self.backbone = backbone
        if config.uses_cnn and self.backbone is None:
            self.backbone = load_backbone(config.cnn, config.verify_block)
        #: whether ``extract`` gives the verification cells (``'cells'``, unit rows)
        self.cells = config.verify_block >= 0 and \
            getattr(self.backbone, 'cells_block', -1) == config.verify_block

    def network_identity(self) -> dict[str, Any]:
        if self.backbone is None:
            return {}
        return {'identity': self.backbone.identity,
                'weights_sha256': self.backbone.weights_sha256,
                'channels': self.backbone.channels,
                'grid': list(self.backbone.grid)}

    @property
    def cells_grid(self) -> tuple[int, int] | None:
        return tuple(self.backbone.cells_grid) if self.cells else None

    def extract(self, rgb: np.ndarray) -> Descriptors:
        """``rgb``: ``(H, W, 3)`` uint8 -> ``{method: descriptor}`` for the configured methods."""
        cfg = self.config
        rgb = check_rgb(rgb)
        if cfg.crop_bottom:
            if cfg.crop_bottom >= rgb.shape[0] - 8:
                raise ValueError(f'crop_bottom {cfg.crop_bottom} leaves too little of a '
                                 f'{rgb.shape[0]}-row image')
            rgb = rgb[:rgb.shape[0] - cfg.crop_bottom]
        out: Descriptors = {}
        if 'sad' in cfg.methods or 'hog' in cfg.methods:
            grey = to_grey(rgb)
            if 'sad' in cfg.methods:
                small = resize(grey, cfg.sad.width, cfg.sad.height, cfg.resize)
                out['sad'] = sad_descriptor(small, cfg.sad)
            if 'hog' in cfg.methods:
                mid = resize(grey, cfg.hog.width, cfg.hog.height, cfg.resize)
                out['hog'] = hog_descriptor(mid, cfg.hog)
        if cfg.uses_cnn:
            if self.cells:
                fmap, tap = self.backbone.feature_maps(rgb)
                out['cells'] = unit_cells(tap)
            else:
                fmap = self.backbone.feature_map(rgb)
            if 'cnn' in cfg.methods:
                out['cnn'] = pooled_max(fmap)
            if 'cnnd' in cfg.methods:
                out['cnnd'] = argmax_coordinates(fmap)
        return out

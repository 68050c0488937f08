"""Reading traverses (image folders, rosbag2 bags, stored maps) into descriptor stores."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import sys
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from mpf_ros.core.config import ExtractorConfig
from mpf_ros.core.errors import MapFormatError, MPFError
from mpf_ros.core.extractor import FeatureExtractor
from mpf_ros.core.imageops import list_images, load_rgb
from mpf_ros.core.store import TemplateStore, build_store, read_metadata_csv

log = logging.getLogger('mpf_ros')


class Progress:
    """A one-line progress indicator on stderr for long runs (silent when not a terminal)."""

    def __init__(self, total: int, label: str) -> None:
        self.total, self.label = total, label
        self.t0 = time.perf_counter()
        self.last = 0.0
        self.tty = sys.stderr.isatty()

    def __call__(self, done: int) -> None:
        now = time.perf_counter()
        if done == self.total or now - self.last > 2.0:
            self.last = now
            rate = done / max(now - self.t0, 1e-9)
            msg = f'{self.label}: {done}/{self.total} frames, {rate:.1f} fps'
            if self.tty:
                print('\r' + msg, end='\n' if done == self.total else '', file=sys.stderr,
                      flush=True)
            elif done == self.total or done % 500 < rate * 2.1:
                log.info(msg)


def is_store(path: Path) -> bool:
    return Path(path).is_file() and Path(path).suffix in ('.npz', '.mpfmap')


def is_bag(path: Path) -> bool:
    p = Path(path)
    return p.is_dir() and (p / 'metadata.yaml').is_file() or p.suffix in ('.mcap', '.db3')


def iter_frames(source: Path, topic: str | None = None) -> tuple[list[str], Iterator[np.ndarray],
                                                                 np.ndarray | None]:
    """``(names, frames, timestamps)`` of a folder of images or a rosbag2 bag."""
    source = Path(source)
    if is_bag(source):
        from mpf_ros.bags import read_bag_images
        names, frames, stamps = read_bag_images(source, topic)
        return names, frames, stamps
    files = list_images(source)
    return [f.name for f in files], (load_rgb(f) for f in files), None


def build_from_source(source: Path, config: ExtractorConfig, extractor: FeatureExtractor | None
                      = None, metadata: Path | None = None, topic: str | None = None,
                      label: str = 'extract') -> TemplateStore:
    names, frames, stamps = iter_frames(source, topic)
    extractor = extractor or FeatureExtractor(config)
    ts, pos, kind = (stamps, None, '')
    if metadata is not None:
        ts_csv, pos, kind = read_metadata_csv(metadata, names)
        if np.isfinite(ts_csv).any():
            ts = ts_csv
    return build_store(frames, extractor, names, timestamps=ts, positions=pos,
                       position_kind=kind, source=str(source),
                       progress=Progress(len(names), f'{label} {source}'))


def cache_key(source: Path, config: ExtractorConfig, topic: str | None) -> str:
    source = Path(source).resolve()
    listing = sorted((p.name, p.stat().st_size) for p in source.iterdir()) if source.is_dir() \
        else [(source.name, source.stat().st_size)]
    payload = json.dumps([str(source), topic, config.descriptor_dict(), list(config.methods),
                          listing], sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def load_or_build(source: Path, config: ExtractorConfig, extractor: FeatureExtractor | None,
                  cache_dir: Path | None, topic: str | None = None, label: str = 'extract'
                  ) -> TemplateStore:
    """A stored map as is; a folder or bag extracted (through ``cache_dir`` when given)."""
    source = Path(source)
    if is_store(source):
        return TemplateStore.load(source)
    if not source.exists():
        raise MPFError(f'{source} does not exist (expected an image folder, a bag or a map)')
    if cache_dir is not None:
        cached = Path(cache_dir) / f'{source.name}-{cache_key(source, config, topic)}.npz'
        if cached.is_file():
            try:
                store = TemplateStore.load(cached)
                log.info('using cached descriptors %s', cached)
                return store
            except MapFormatError as err:
                log.warning('ignoring bad cache file %s: %s', cached, err)
        store = build_from_source(source, config, extractor, topic=topic, label=label)
        store.save(cached)
        return store
    return build_from_source(source, config, extractor, topic=topic, label=label)


def extractor_config(methods=None, layer: int | None = None, backbone: str | None = None,
                     model_path: str | None = None, device: str | None = None,
                     resize: str | None = None, crop_bottom: int | None = None
                     ) -> ExtractorConfig:
    cfg = ExtractorConfig() if methods is None else ExtractorConfig(methods=methods)
    cnn = cfg.cnn
    changes = {k: v for k, v in (('layer', layer), ('backbone', backbone),
                                 ('model_path', model_path), ('device', device)) if v is not None}
    if changes:
        cnn = dataclasses.replace(cnn, **changes)
    top = {k: v for k, v in (('resize', resize), ('crop_bottom', crop_bottom)) if v is not None}
    return dataclasses.replace(cfg, cnn=cnn, **top)

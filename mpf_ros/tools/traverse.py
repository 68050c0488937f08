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
from mpf_ros.core.describe.extractor import FeatureExtractor
from mpf_ros.core.describe.imageops import list_images, load_rgb
from mpf_ros.core.map.build import build_store, read_metadata_csv
from mpf_ros.core.map.store import TemplateStore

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


def iter_frames(source: Path, topic: str | None = None, stamp_source: str = 'header',
                transform=None) -> tuple[list[str], Iterator[np.ndarray], np.ndarray | None]:
    """``(names, frames, timestamps)`` of a folder of images or a rosbag2 bag; ``transform``
    (an RGB frame -> RGB frame function, e.g. a synthetic viewpoint shift) is applied to each
    frame as it is read."""
    source = Path(source)
    if is_bag(source):
        from mpf_ros.bags import read_bag_images
        names, frames, stamps = read_bag_images(source, topic, stamp_source)
    else:
        files = list_images(source)
        names, frames, stamps = [f.name for f in files], (load_rgb(f) for f in files), None
    if transform is not None:
        frames = (transform(f) for f in frames)
    return names, frames, stamps


def _sad_thumbnail(rgb: np.ndarray, config: ExtractorConfig) -> np.ndarray:
    from mpf_ros.core.describe.imageops import resize, to_grey
    from mpf_ros.core.describe.sad import sad_descriptor
    small = resize(to_grey(rgb), config.sad.width, config.sad.height, config.resize)
    return sad_descriptor(small, config.sad)


def build_from_source(source: Path, config: ExtractorConfig, extractor: FeatureExtractor | None
                      = None, metadata: Path | None = None, topic: str | None = None,
                      label: str = 'extract', pose_topic: str | None = None,
                      max_pose_gap: float = 1.0, min_spacing: float | None = None,
                      min_change: float | None = None, stamp_source: str = 'header',
                      thumbnails: bool = False, cluster: str | None = None,
                      transform=None, verify_dims: int | None = None) -> TemplateStore:
    """A map of every frame of ``source``, or of its keyframes.

    ``pose_topic`` (bags): each image's pose interpolated from that topic at the image's
    stamp (``core.map.poses.interpolate``); images without a pose are dropped and counted.
    ``min_spacing`` (metres; needs poses from the bag or ``metadata``): keep a frame only once
    the robot moved that far from the last kept one. ``min_change`` (grey levels): keep a
    frame only when it differs that much from the last kept one (``KeyframeByChange``).
    What was kept and why is logged and stored in ``stats['keyframes']``.
    ``cluster`` (``'local:N'`` or a Dask scheduler address): the descriptors are extracted on
    that cluster's workers (``tools/cluster.py``); the map is the same. ``transform``: applied
    to every frame before anything else (``iter_frames``). ``verify_dims``: the map's
    verification cells projected onto that many of their leading directions (``build-map``),
    or kept in all channels with None (a descriptor file that ``evaluate`` caches: the map it
    is matched as projects them, as a query the map's basis does).
    """
    from collections import Counter
    from mpf_ros.core.map.poses import KeyframeByChange, PoseError, interpolate, \
        keyframes_by_distance
    from mpf_ros.core.map.segments import find_segments, recording_gaps
    if stamp_source not in ('header', 'bag'):
        raise MPFError(f"--stamp-source: expected 'header' or 'bag', got {stamp_source!r}")
    if max_pose_gap is None or not max_pose_gap > 0:
        raise MPFError(f'--max-pose-gap: expected seconds > 0, got {max_pose_gap}')
    changer = KeyframeByChange(min_change) if min_change is not None else None
    if cluster:
        from mpf_ros.tools.cluster import parse_cluster
        parse_cluster(cluster)  # refuse a bad value before reading anything
    source = Path(source)
    names, frames, stamps = iter_frames(source, topic, stamp_source, transform)
    n = len(names)
    if n == 0:
        raise MPFError(f'{source}: no frames to build a map from')
    extractor = extractor or FeatureExtractor(config)
    ts, pos, kind, yaw, frame_ids = stamps, None, '', None, None
    dropped: Counter = Counter()
    keep = np.ones(n, bool)
    if metadata is not None:
        ts_csv, pos, kind = read_metadata_csv(metadata, names)
        if np.isfinite(ts_csv).any():
            ts = ts_csv
    if pose_topic:
        if not is_bag(source):
            raise PoseError(f'--pose-topic needs a bag as the source; {source} is not one '
                            '(for an image folder, give positions with --metadata)')
        if metadata is not None:
            raise PoseError('--pose-topic and --metadata both give positions: choose one')
        if stamps is None or not np.any(np.asarray(stamps) > 0):
            raise PoseError(f'the images of {source} have no header stamps (all zero): expected '
                            'stamped images to interpolate poses at; pass --stamp-source bag '
                            'to use the recording time of both streams instead')
        from mpf_ros.bags import read_bag_poses
        track = read_bag_poses(source, pose_topic, stamp_source)
        pos, yaw, ok, reasons = interpolate(track, stamps, max_pose_gap)
        kind = track.kind
        yaw = None if kind == 'latlon' else yaw
        frame_ids = [track.frame_id] * n
        for reason, count in reasons.items():
            dropped[f'{reason}' + (f' (> {max_pose_gap:g} s)' if 'gap' in reason else '')] += \
                count
        keep &= ok
        if not keep.any():
            raise PoseError(f'no image of {source} has a pose: images span '
                            f'{np.nanmin(stamps):.3f}..{np.nanmax(stamps):.3f} s, poses on '
                            f'{pose_topic} {track.stamps[0]:.3f}..{track.stamps[-1]:.3f} s '
                            f'({dict(reasons)})')
        log.info('poses from %s (%s, frame %r): %d samples, %d images with a pose',
                 pose_topic, track.source_type, track.frame_id, len(track.stamps),
                 int(ok.sum()))
    if min_spacing is not None:
        if pos is None:
            raise MPFError('--min-spacing needs poses: --pose-topic TOPIC (bags) or --metadata '
                           'CSV with x,y or lat,lon; without poses use --min-change')
        idx = np.flatnonzero(keep & np.isfinite(pos).all(axis=1))
        dropped['without a position'] += int(keep.sum() - len(idx))
        chosen = idx[keyframes_by_distance(pos[idx], kind, min_spacing)]
        dropped[f'closer than {min_spacing:g} m to the last kept frame'] += \
            len(idx) - len(chosen)
        keep[:] = False
        keep[chosen] = True
    kept_names: list[str] = []
    rows: list[int] = []
    progress = Progress(n, f'{label} {source}')

    def kept_frames() -> Iterator[np.ndarray]:
        for i, rgb in enumerate(frames):
            progress(i + 1)
            if not keep[i]:
                continue
            if changer is not None and not changer.keep(_sad_thumbnail(rgb, extractor.config)):
                dropped[f'changed less than {min_change:g} grey levels from the last kept '
                        'frame'] += 1
                continue
            kept_names.append(names[i])
            rows.append(i)
            yield rgb

    if cluster:
        from mpf_ros.tools.cluster import ClusterExtractor, connect
        with connect(cluster) as client:
            store = build_store(kept_frames(), ClusterExtractor(extractor, client), kept_names,
                                source=str(source), thumbnails=thumbnails,
                                verify_dims=verify_dims)
    else:
        store = build_store(kept_frames(), extractor, kept_names, source=str(source),
                            thumbnails=thumbnails, verify_dims=verify_dims)
    r = np.asarray(rows, int)
    store.timestamps = np.full(len(r), np.nan) if ts is None else np.asarray(ts, float)[r]
    if pos is not None:
        store.positions, store.position_kind = np.asarray(pos, float)[r], kind
    store.yaw = None if yaw is None else np.asarray(yaw, float)[r]
    store.frame_ids = None if frame_ids is None else [frame_ids[i] for i in r]
    store.stats['keyframes'] = {'frames_read': n, 'kept': len(r),
                                'dropped': {k: v for k, v in dropped.items() if v}}
    # where the recording is not continuous: a gap in the stamps of the frames read (before
    # any keyframe was chosen), a jump in the poses (core/map/segments.py)
    gaps = np.unique(np.searchsorted(r, recording_gaps(ts)))
    store.segments = find_segments(len(r), store.positions, store.position_kind,
                                   stamp_gaps=gaps[(gaps > 0) & (gaps < len(r))])
    store.validate()
    why = ', '.join(f'{v} {k}' for k, v in dropped.items() if v) or 'none dropped'
    (log.info if dropped else log.debug)('%s: read %d frames, kept %d (%s)', label, n, len(r),
                                         why)
    return store


def cache_key(source: Path, config: ExtractorConfig, topic: str | None,
              variant: str = '') -> str:
    source = Path(source).resolve()
    listing = sorted((p.name, p.stat().st_size) for p in source.iterdir()) if source.is_dir() \
        else [(source.name, source.stat().st_size)]
    parts = [str(source), topic, config.descriptor_dict(), list(config.methods), listing]
    if variant:  # a transformed traverse (the key of an untransformed one is unchanged)
        parts.append(variant)
    payload = json.dumps(parts, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def load_or_build(source: Path, config: ExtractorConfig, extractor: FeatureExtractor | None,
                  cache_dir: Path | None, topic: str | None = None, label: str = 'extract',
                  transform=None, variant: str = '') -> TemplateStore:
    """A stored map as is; a folder or bag extracted (through ``cache_dir`` when given).
    ``transform`` is applied to every frame before extraction (``iter_frames``); ``variant``
    names it in the cache key (required with a transform)."""
    source = Path(source)
    if transform is not None and not variant:
        raise ValueError('load_or_build: a transform needs a variant name for the cache')
    if is_store(source):
        if transform is not None:
            raise MPFError(f'{source} is a stored map or descriptor file: a frame transform '
                           f'({variant}) needs the images (an image folder or a bag)')
        return TemplateStore.load(source)
    if not source.exists():
        raise MPFError(f'{source} does not exist (expected an image folder, a bag or a map)')
    if cache_dir is not None:
        cached = Path(cache_dir) / \
            f'{source.name}-{cache_key(source, config, topic, variant)}.npz'
        if cached.is_file():
            try:
                store = TemplateStore.load(cached)
                log.info('using cached descriptors %s', cached)
                return store
            except MapFormatError as err:
                log.warning('ignoring bad cache file %s: %s', cached, err)
        store = build_from_source(source, config, extractor, topic=topic, label=label,
                                  transform=transform)
        store.save(cached)
        return store
    return build_from_source(source, config, extractor, topic=topic, label=label,
                             transform=transform)


def extractor_config(methods=None, layer: int | None = None, backbone: str | None = None,
                     model_path: str | None = None, device: str | None = None,
                     resize: str | None = None, crop_bottom: int | None = None,
                     runtime: str | None = None) -> ExtractorConfig:
    cfg = ExtractorConfig() if methods is None else ExtractorConfig(methods=methods)
    cnn = cfg.cnn
    changes = {k: v for k, v in (('layer', layer), ('backbone', backbone),
                                 ('model_path', model_path), ('device', device),
                                 ('runtime', runtime)) if v is not None}
    if changes:
        cnn = dataclasses.replace(cnn, **changes)
    top = {k: v for k, v in (('resize', resize), ('crop_bottom', crop_bottom)) if v is not None}
    return dataclasses.replace(cfg, cnn=cnn, **top)

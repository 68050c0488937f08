"""Building a template store from frames: the extractor over every reference frame, the
optional metadata CSV (timestamps, positions), thumbnails and the verification cells, into a
``TemplateStore`` (``core/map/store.py``, which holds the file format).
"""

from __future__ import annotations

import csv
import os
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from mpf_ros.core.describe.cells import MAP_DIMS, Cells
from mpf_ros.core.errors import MapFormatError
from mpf_ros.core.map.store import (ASPECT_TOLERANCE, TemplateStore, make_thumbnail,
                                    pack_thumbnails)

def read_metadata_csv(path: Path, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray | None,
                                                                  str]:
    """Per-frame metadata: columns ``timestamp``, and ``x,y`` or ``lat,lon`` (all optional).

    Rows match frames by a ``name``/``filename`` column when present, else by order.
    Returns ``(timestamps (N,), positions (N, 2) or None, position_kind)``.
    """
    with open(path, newline='') as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise MapFormatError(f'{path}: metadata CSV has no rows')
    cols = {c.strip().lower(): c for c in rows[0].keys()}
    key = cols.get('name') or cols.get('filename')
    if key:
        by_name = {Path(r[key]).name: r for r in rows}
        try:
            ordered = [by_name[Path(n).name] for n in names]
        except KeyError as err:
            raise MapFormatError(f'{path}: no metadata row for image {err}') from err
    else:
        if len(rows) != len(names):
            raise MapFormatError(f'{path}: {len(rows)} metadata rows for {len(names)} images')
        ordered = rows
    n = len(names)
    ts = np.full(n, np.nan)
    if 'timestamp' in cols:
        ts = np.array([float(r[cols['timestamp']]) for r in ordered])
    kind = 'xy' if 'x' in cols and 'y' in cols else 'latlon' if 'lat' in cols and 'lon' in cols \
        else ''
    pos = None
    if kind:
        a, b = ('x', 'y') if kind == 'xy' else ('lat', 'lon')
        pos = np.array([[float(r[cols[a]]), float(r[cols[b]])] for r in ordered])
    return ts, pos, kind


def build_store(frames: Iterable[np.ndarray], extractor, names: Sequence[str],
                timestamps: np.ndarray | None = None, positions: np.ndarray | None = None,
                position_kind: str = '', source: str = '', progress=None,
                yaw: np.ndarray | None = None, frame_ids: Sequence[str] | None = None,
                thumbnails: bool = False, verify_dims: int | None = MAP_DIMS) -> TemplateStore:
    """Extract every frame of a reference traverse into a ``TemplateStore`` (with
    ``thumbnails``, a small JPEG of each frame too, for the node's debug image).

    ``names`` may be a list that the ``frames`` iterator fills while it runs (a keyframe
    filter decides which frames become templates only as it reads them); it is read after
    the last frame.

    When the extractor gives verification cells, they are kept: projected onto the map's
    own ``verify_dims`` leading directions (a map), or with ``verify_dims=None`` in all the
    network's channels (a query traverse, matched against another map's directions)."""
    per_method: dict[str, list[np.ndarray]] = {m: [] for m in extractor.config.methods}
    thumbs: list[bytes] = []
    cells: list[np.ndarray] = []
    frame_size = None
    t0 = time.perf_counter()
    # extractors with an ``extract_stream`` (the cluster one) extract many frames at a time,
    # elsewhere, and hand them back in order
    stream = extractor.extract_stream(frames) if hasattr(extractor, 'extract_stream') else \
        ((rgb, extractor.extract(rgb)) for rgb in frames)
    for i, (rgb, desc) in enumerate(stream):
        h, w = np.asarray(rgb).shape[:2]
        if frame_size is None:
            frame_size = (int(w), int(h))
        elif abs((w / h) / (frame_size[0] / frame_size[1]) - 1.0) > ASPECT_TOLERANCE:
            names_i = names[i] if i < len(names) else f'#{i}'
            raise MapFormatError(
                f'frame {names_i} is {w}x{h} but the traverse started with '
                f'{frame_size[0]}x{frame_size[1]} frames: one map needs one camera geometry')
        for m in per_method:
            per_method[m].append(desc[m])
        if 'cells' in desc:
            cells.append(desc['cells'])
        if thumbnails:
            thumbs.append(make_thumbnail(np.asarray(rgb)))
        if progress is not None:
            progress(i + 1)
    spent = time.perf_counter() - t0
    n = len(per_method[extractor.config.methods[0]])
    if n != len(names):
        raise MapFormatError(f'{n} frames but {len(names)} names')
    store = TemplateStore(
        extractor=extractor.config, network=extractor.network_identity(),
        descriptors={m: np.stack(v) for m, v in per_method.items()}, names=list(names),
        timestamps=np.full(n, np.nan) if timestamps is None else np.asarray(timestamps, float),
        positions=positions, position_kind=position_kind, source=source,
        # a timing would make two builds of the same input differ: not in reproducible ones
        stats={} if os.environ.get('SOURCE_DATE_EPOCH') else
        {'extract_ms_mean': 1000.0 * spent / max(n, 1)}, frame_size=frame_size,
        yaw=None if yaw is None else np.asarray(yaw, float),
        frame_ids=None if frame_ids is None else [str(f) for f in frame_ids],
        thumbnails=pack_thumbnails(thumbs) if thumbnails else None,
        verification=_cells_of(cells, extractor, n, verify_dims))
    store.validate()
    return store


def _cells_of(cells: list[np.ndarray], extractor, n: int, dims: int | None) -> Cells | None:
    """The verification data of a traverse from each frame's unit cells (None when the
    extractor gave none, or not for every frame)."""
    if n == 0 or len(cells) != n:
        return None
    from mpf_ros.core.describe.cells import quantise_rows
    rows = np.stack(cells)
    grid = getattr(extractor, 'cells_grid', None)
    if grid is None:
        side = int(round(np.sqrt(rows.shape[1])))
        grid = (side, rows.shape[1] // side)
    raw = Cells(quantise_rows(rows), grid, extractor.config.verify_block)
    return raw if dims is None else raw.projected(dims)


def concatenate(stores: Sequence[TemplateStore], verify_dims: int | None = MAP_DIMS
                ) -> TemplateStore:
    """One map of several traverses, in order, each its own segment (and its own segments
    within, ``core/map/segments.py``): a route mapped in pieces, or twice. The traverses
    must come from one camera geometry and one extractor; their verification cells (kept in
    all the network's channels, ``verify_dims=None`` when each was built) are projected
    together onto the map's ``verify_dims`` directions."""
    import dataclasses
    from mpf_ros.core.map.segments import Segments
    if not stores:
        raise MapFormatError('no traverses to make a map of')
    head = stores[0]
    if len(stores) == 1:
        cells = head.verification
        if cells is not None and verify_dims is not None:
            return dataclasses.replace(head, verification=cells.projected(verify_dims))
        return head
    for s in stores[1:]:
        if s.extractor.descriptor_dict() != head.extractor.descriptor_dict() or \
                s.methods != head.methods or s.network != head.network:
            raise MapFormatError(f'{s.source}: extracted with other settings than {head.source}:'
                                 ' expected one extractor for every traverse of a map')
        if head.frame_size and s.frame_size and abs(
                (s.frame_size[0] / s.frame_size[1]) / (head.frame_size[0] / head.frame_size[1])
                - 1.0) > ASPECT_TOLERANCE:
            raise MapFormatError(f'{s.source} has {s.frame_size[0]}x{s.frame_size[1]} frames, '
                                 f'{head.source} {head.frame_size[0]}x{head.frame_size[1]}: '
                                 'one map needs one camera geometry')
    kinds = {s.position_kind if s.positions is not None else '' for s in stores}
    if len(kinds) > 1:
        raise MapFormatError(f'the traverses give positions of different kinds ({sorted(kinds)})'
                             ': expected poses for all of them, of one kind, or for none')
    kind = kinds.pop()
    starts, reasons, offset = [], [], 0
    for s in stores:
        seg = s.segmentation
        starts += [offset + int(b) for b in seg.starts]
        reasons += ['source' if i == 0 else r for i, r in enumerate(seg.reasons)]
        offset += s.n_templates
    reasons[0] = 'start'
    cells = [s.verification for s in stores]
    verification = None
    if all(c is not None and c.basis is None for c in cells):
        raw = Cells(np.concatenate([c.codes for c in cells]), cells[0].grid, cells[0].block)
        verification = raw if verify_dims is None else raw.projected(verify_dims)
    thumbs = None
    if all(s.thumbnails is not None for s in stores):
        thumbs = pack_thumbnails([s.thumbnail_bytes(i) for s in stores
                                  for i in range(s.n_templates)])
    has_yaw = all(s.yaw is not None for s in stores)
    has_frames = all(s.frame_ids is not None for s in stores)
    n = offset
    store = TemplateStore(
        extractor=head.extractor, network=dict(head.network),
        descriptors={m: np.concatenate([s.stored(m).array() for s in stores])
                     for m in head.methods},
        names=[n_ for s in stores for n_ in s.names],
        timestamps=np.concatenate([np.asarray(s.timestamps, float) for s in stores]),
        positions=np.concatenate([s.positions for s in stores]) if kind else None,
        position_kind=kind, source=','.join(s.source for s in stores),
        stats={'traverses': [{'source': s.source, 'templates': s.n_templates,
                              **({'keyframes': s.stats['keyframes']}
                                 if 'keyframes' in s.stats else {})} for s in stores]},
        frame_size=head.frame_size,
        yaw=np.concatenate([s.yaw for s in stores]) if has_yaw and kind else None,
        frame_ids=[f for s in stores for f in s.frame_ids] if has_frames else None,
        thumbnails=thumbs, verification=verification,
        segments=Segments(n, starts, reasons))
    store.validate()
    return store

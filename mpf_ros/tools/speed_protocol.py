"""Apply the speed and stop protocol (``mpf_ros.core.eval.speeds``) to a reference / query pair of
descriptor stores: ``evaluate`` and ``ablation`` share it."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from mpf_ros.core.errors import MPFError
from mpf_ros.core.describe.imageops import sensor_noise, viewpoint_shift
from mpf_ros.core.eval.metrics import GroundTruth
from mpf_ros.core.eval.speeds import (QuerySchedule, check_stride, profile, query_stride,
                                 reference_stride_ground_truth, schedule_ground_truth)
from mpf_ros.core.map.store import TemplateStore

log = logging.getLogger('mpf_ros')


#: The default sensor noise of a repeated frame (``--stop-noise``), in grey levels.
STOP_NOISE = 3.0


def add_arguments(p) -> None:
    from mpf_ros.core.eval.speeds import PROFILES
    p.add_argument('--query-stride', type=int, default=1, help='use every K-th query frame '
                   '(a robot K times faster than during mapping, or a camera at 1/K the rate); '
                   "'matches' frames are then indices into the strided traverse")
    p.add_argument('--reference-stride', type=int, default=1, help='build the map from every '
                   'K-th reference frame (the robot K times slower than during mapping)')
    p.add_argument('--reference-min-change', type=float, metavar='GREY_LEVELS',
                   help="build the map of keyframes only, as build-map --min-change does "
                   '(needs the sad method); the ground truth follows')
    p.add_argument('--query-min-change', type=float, metavar='GREY_LEVELS',
                   help='drop query frames that changed less than this from the last kept one '
                   '(a robot that does not stop where the mapping run stopped)')
    p.add_argument('--speed-profile', choices=sorted(PROFILES), help='a named, deterministic '
                   'speed profile mixing strides 1-3, half speed and stops (frames repeated '
                   'with sensor noise); see mpf_ros/core/eval/speeds.py')
    p.add_argument('--stop-noise', type=float, default=STOP_NOISE, metavar='GREY_LEVELS',
                   help='the sensor noise of the frames a profile repeats (a stopped camera): '
                   'independent Gaussian pixel noise of this many grey levels at the stored '
                   'resolution (default %(default)g; a camera whose frames were downsampled '
                   'for storage has less per stored pixel: 0.25 is 3 grey levels at 640 x 480 '
                   'averaged down to 64 x 32)')
    p.add_argument('--query-viewpoint-shift', type=float, metavar='FRACTION',
                   help='a synthetic viewpoint change of the query (images only): each '
                   "frame's content moved sideways by FRACTION of its width (> 0: to the left, "
                   'a camera turned right), the new strip mirrored from the edge '
                   '(core/imageops.viewpoint_shift); in (-0.5, 0.5)')


def describe(args) -> dict:
    return {'query_stride': int(args.query_stride),
            'reference_stride': int(args.reference_stride),
            'reference_min_change': getattr(args, 'reference_min_change', None),
            'query_min_change': getattr(args, 'query_min_change', None),
            'speed_profile': getattr(args, 'speed_profile', None),
            'query_viewpoint_shift': getattr(args, 'query_viewpoint_shift', None),
            'stop_noise': float(getattr(args, 'stop_noise', STOP_NOISE))}


def query_transform(args):
    """``(transform, cache variant)`` of the query frames for the protocol's viewpoint shift,
    ``(None, '')`` without one."""
    frac = getattr(args, 'query_viewpoint_shift', None)
    if not frac:
        return None, ''
    from functools import partial
    return partial(viewpoint_shift, frac=float(frac)), \
        f'viewpoint shift {float(frac):g} (horizontal, mirrored edge)'


def validate(args) -> None:
    """Refuse bad protocol values (with the reason) before any work is done."""
    from mpf_ros.core.eval.speeds import PROFILES
    qs = check_stride('--query-stride', args.query_stride)
    check_stride('--reference-stride', args.reference_stride)
    qmc = getattr(args, 'query_min_change', None)
    if qmc is not None:
        from mpf_ros.core.map.poses import KeyframeByChange
        KeyframeByChange(qmc)
        if qs != 1 or getattr(args, 'speed_profile', None):
            raise MPFError('--query-min-change sets the query frames itself: give it without '
                           '--query-stride and --speed-profile')
    mc = getattr(args, 'reference_min_change', None)
    if mc is not None:
        from mpf_ros.core.map.poses import KeyframeByChange
        KeyframeByChange(mc)  # the range check
        if args.reference_stride != 1:
            raise MPFError('--reference-min-change and --reference-stride both thin the map: '
                           'choose one')
    shift = getattr(args, 'query_viewpoint_shift', None)
    if shift is not None and not (np.isfinite(shift) and -0.5 < shift < 0.5):
        raise MPFError(f'--query-viewpoint-shift: expected a fraction in (-0.5, 0.5), got '
                       f'{shift}')
    noise = getattr(args, 'stop_noise', STOP_NOISE)
    if noise is None or not (np.isfinite(noise) and 0.0 <= noise <= 100.0):
        raise MPFError(f'--stop-noise: expected grey levels in [0, 100], got {noise}')
    name = getattr(args, 'speed_profile', None)
    if name:
        if name not in PROFILES:
            raise MPFError(f'--speed-profile: expected one of {sorted(PROFILES)}, got {name!r}')
        if qs != 1:
            raise MPFError('--speed-profile sets the query speed itself: give it without '
                           '--query-stride')


def schedule_for(args, n_query: int, query: TemplateStore | None = None) -> QuerySchedule:
    validate(args)
    qmc = getattr(args, 'query_min_change', None)
    if qmc is not None:
        from mpf_ros.core.map.poses import KeyframeByChange
        if query is None or 'sad' not in query.descriptors:
            raise MPFError('--query-min-change measures change on the SAD thumbnails: add sad '
                           'to --methods')
        rows = KeyframeByChange.select(query.descriptors['sad'], qmc)
        log.info('--query-min-change %g: kept %d of %d query frames', qmc, len(rows), n_query)
        return QuerySchedule(rows, np.zeros(len(rows), bool), f'query-min-change-{qmc:g}')
    if getattr(args, 'speed_profile', None):
        return profile(args.speed_profile, n_query)
    return query_stride(n_query, int(args.query_stride))


def load_frames(source: Path, indices, topic: str | None = None,
                transform=None) -> dict[int, np.ndarray]:
    """The RGB frames ``indices`` of an image folder or bag (one pass, only those kept),
    through ``transform`` when given."""
    from mpf_ros.tools.traverse import iter_frames
    want = set(int(i) for i in indices)
    _, frames, _ = iter_frames(Path(source), topic)
    out = {}
    for i, frame in enumerate(frames):
        if i in want:
            out[i] = frame if transform is None else transform(frame)
        if len(out) == len(want):
            break
    return out


def apply(ref: TemplateStore, query: TemplateStore, gt: GroundTruth, args,
          query_source: Path | None = None, topic: str | None = None, extractor=None,
          schedule: QuerySchedule | None = None
          ) -> tuple[TemplateStore, TemplateStore, GroundTruth]:
    """The strided map, the query as the protocol shows it, and their ground truth.

    Repeated frames (stops, half speed) are extracted again from the query images with fresh
    sensor noise; when the query is a stored descriptor file without images they are exact
    copies (logged)."""
    k_ref = check_stride('--reference-stride', args.reference_stride)
    if schedule is None:
        schedule = schedule_for(args, query.n_templates, query)
    if k_ref > 1:
        gt = reference_stride_ground_truth(gt, k_ref, ref.n_templates)
        ref = ref.subset(slice(None, None, k_ref))
    min_change = getattr(args, 'reference_min_change', None)
    if min_change is not None:
        from mpf_ros.core.map.poses import KeyframeByChange
        from mpf_ros.core.eval.speeds import keyframe_ground_truth
        if 'sad' not in ref.descriptors:
            raise MPFError('--reference-min-change measures change on the SAD thumbnails: add '
                           'sad to --methods')
        rows = KeyframeByChange.select(ref.descriptors['sad'], min_change)
        log.info('--reference-min-change %g: kept %d of %d reference frames', min_change,
                 len(rows), ref.n_templates)
        gt = keyframe_ground_truth(gt, rows, ref.n_templates)
        ref = ref.subset(rows)
    gt = schedule_ground_truth(gt, schedule)
    identity = len(schedule) == query.n_templates and \
        np.array_equal(schedule.source, np.arange(query.n_templates))
    if identity:
        return ref, query, gt
    out = query.subset(schedule.source)
    repeats = np.flatnonzero(schedule.repeat)
    if repeats.size == 0:
        return ref, out, gt
    from mpf_ros.tools.traverse import is_store
    if query_source is None or is_store(Path(query_source)):
        log.warning('%d repeated frames of %s are exact copies: the query is a descriptor file '
                    'without images, so no sensor noise can be added', repeats.size,
                    schedule.name)
        return ref, out, gt
    if extractor is None:
        from mpf_ros.core.describe.extractor import FeatureExtractor
        extractor = FeatureExtractor(dataclasses.replace(query.extractor,
                                                         methods=tuple(query.methods)))
    frames = load_frames(Path(query_source), schedule.source[repeats], topic,
                         query_transform(args)[0])
    desc = {m: a.copy() for m, a in out.descriptors.items()}
    cells = {}
    for t in repeats:
        noisy = sensor_noise(frames[int(schedule.source[t])], seed=int(t),
                             sigma=float(getattr(args, 'stop_noise', STOP_NOISE)))
        d = extractor.extract(noisy)
        for m in desc:
            desc[m][t] = d[m]
        if 'cells' in d:
            cells[int(t)] = d['cells']
    if out.verification is not None:
        out = dataclasses.replace(out, verification=out.verification.replaced(cells)
                                  if len(cells) == repeats.size else None)
    log.info('%s: %d of %d frames are repeats, extracted again with sensor noise (%g grey '
             'levels)', schedule.name, repeats.size, len(schedule),
             float(getattr(args, 'stop_noise', STOP_NOISE)))
    return ref, dataclasses.replace(out, descriptors=desc), gt

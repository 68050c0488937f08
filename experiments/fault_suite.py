"""The faults a robot meets, built from the development data, and how the localizer copes.

For each development pair and direction (robust preset, the query at its own rate), the
query and the map are altered:

* ``hole-short``, ``hole-long``: the map lacks a stretch of 10 or 40 templates (a paused
  recording, a route mapped in pieces); ``holes``: three holes of 10. The map's segments
  say where (``TemplateStore.subset``); the query walks through the missing places.
* ``kidnap-forward``, ``kidnap-back``: the query jumps ahead by 30 % of the route, or back
  by 40 % (and drives that stretch again).
* ``laps-two``: a map of the route twice, two recordings taken at alternate frames (each a
  segment; a template of either within the ground truth's tolerance is right), beside
  ``lap-one``, the first of them alone; with positions (one metre a frame), and without
  (``-no-poses``: then the map cannot know that the laps hold the same places).
* ``detour``: the query leaves the route for 30 frames of another dataset (places the map
  has nothing of) and rejoins it 10 places on.
* ``occlusion-K``: K = 1, 5, 15, 30 black frames while the robot drives on.
* ``restart``: the camera restarts: 8 frames never arrive (a gap in the stamps).

Per case: R@1 over the frames whose true place is in the map, precision and recall of
``accepted`` (precision null when nothing is accepted, with the count), accepted frames off
the route (no template of the map is right), and after the fault: frames to the first right
match and to the first right acceptance, wrong acceptances in between, and the frames to the
first right acceptance of the same stretch started cold (a fresh localizer), which the
recovery is held against. Writes JSON with its provenance.

    python -m experiments.fault_suite [--datasets gardens_point,corridor,nordland_64x32]
        [--nordland-frames 1200] [--out results/faults/faults.json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.core.describe.cells import Cells
from mpf_ros.core.eval.metrics import GroundTruth
from mpf_ros.core.map.build import build_store, concatenate
from mpf_ros.core.map.segments import Segments
from mpf_ros.tools.evaluate import run_on_descriptors
from mpf_ros.tools.provenance import provenance
from mpf_ros.tools.traverse import extractor_config, load_or_build

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / 'shared' / 'data'
PAIRS = {'gardens_point': ('day_right', 'night_right'), 'corridor': ('ref', 'query'),
         'nordland_64x32': ('summer', 'winter')}
#: where each dataset's detour frames come from (another dataset: places no map here holds)
DETOUR_FROM = {'gardens_point': ('nordland_64x32', 'winter', 1500),
               'corridor': ('nordland_64x32', 'winter', 1500),
               'nordland_64x32': ('gardens_point', 'night_right', 60)}
METHODS = ('sad', 'hog', 'cnn', 'cnnd')
#: the promise a recovery is held to: within this many frames of the fault's end, wherever
#: the same stretch started cold is accepted within as many
RECOVER_WITHIN = 10
COLD_FRAMES = 60
BLACK = 'black'


def splice(like, parts) -> 'TemplateStore':  # noqa: F821 - a TemplateStore
    """A query traverse of the rows of several traverses, in order: ``parts`` is a list of
    ``(store, rows)``."""
    desc = {m: np.concatenate([np.asarray(s.stored(m).rows(np.asarray(r, int)))
                               for s, r in parts]) for m in like.methods}
    codes = np.concatenate([s.verification.codes[np.asarray(r, int)] for s, r in parts])
    names = [f'{s.source}#{i}' for s, r in parts for i in r]
    return dataclasses.replace(
        like, descriptors=desc, names=names, timestamps=np.full(len(names), np.nan),
        positions=None, yaw=None, frame_ids=None, thumbnails=None, segments=None,
        verification=Cells(codes, like.verification.grid, like.verification.block))


def black_store(like, extractor):
    w, h = like.frame_size
    return build_store([np.zeros((h, w, 3), np.uint8)], extractor, ['black'],
                       verify_dims=None)


class Case:
    """One fault: the map (``ref`` rows ``keep``, or a store), the query as a list of
    original query frames (None: a frame with no true place in the map), its ground truth,
    where the fault starts and where the robot is back on a mapped, visible route."""

    def __init__(self, name, store, frames, gt, start=None, end=None, query=None):
        self.name, self.store, self.frames, self.gt = name, store, frames, gt
        self.start, self.end, self.query = start, end, query


def remap(gt_sets, frames, index_of) -> GroundTruth:
    """Ground truth of a spliced query on an altered map: each frame's true templates (in
    the original map's numbering, ``gt_sets``) through ``index_of`` (original -> new
    templates, several for a place mapped twice)."""
    out = []
    for f in frames:
        if f is None:
            out.append(frozenset())
            continue
        out.append(frozenset(k for r in gt_sets[f] for k in index_of.get(r, ())))
    return GroundTruth(out)


def cases(ds: str, ref, query, gt_sets, window: tuple[int, int], other, black) -> list[Case]:
    n = ref.n_templates
    w0, w1 = window
    span = list(range(w0, w1))
    length = w1 - w0
    at = w0 + int(0.4 * length)
    ident = {r: (r,) for r in range(n)}
    out = [Case('baseline', ref, span, remap(gt_sets, span, ident))]

    def place(f: int) -> int:  # the map's template nearest the query frame's true place
        g = sorted(gt_sets[f])
        return g[len(g) // 2] if g else f

    def holes(name, starts, size):
        removed = set()
        for s in starts:
            removed |= set(range(place(s), place(s) + size))
        keep = np.array([r for r in range(n) if r not in removed])
        index_of = {int(r): (i,) for i, r in enumerate(keep)}
        g = remap(gt_sets, span, index_of)
        off = [i for i in range(len(span)) if not g.has_match(i)]
        back = next((i for i in range(off[-1] + 1, len(span)) if g.has_match(i)), None) \
            if off else None
        return Case(name, ref.subset(keep, holes=True), span, g, off[0] if off else None,
                    back)

    out.append(holes('hole-short', [at], 10))
    out.append(holes('hole-long', [at], 40))
    out.append(holes('holes', [w0 + int(f * length) for f in (0.25, 0.5, 0.75)], 10))

    def jump(name, a, b):
        frames = list(range(w0, a)) + list(range(b, w1))
        return Case(name, ref, frames, remap(gt_sets, frames, ident), a - w0, a - w0)

    out.append(jump('kidnap-forward', at, at + int(0.3 * length)))
    back_at = w0 + int(0.6 * length)
    out.append(jump('kidnap-back', back_at, back_at - int(0.4 * length)))
    out.append(jump('restart', at, at + 8))
    # two recordings of the route, at alternate frames: each one segment of the map
    # (with positions, one metre a frame along the route: the map knows that a place of one
    # lap is a place of the other; without, it cannot)
    even, odd = np.arange(0, n, 2), np.arange(1, n, 2)
    laps = {int(r): ((int(r) // 2,) if r % 2 == 0 else (len(even) + int(r) // 2,))
            for r in range(n)}
    one = {int(r): (int(r) // 2,) for r in even}
    posed = dataclasses.replace(ref, positions=np.stack([np.arange(n, dtype=float),
                                                         np.zeros(n)], 1), position_kind='xy')
    for suffix, m in (('', posed), ('-no-poses', ref)):
        lap1, lap2 = m.subset(even), m.subset(odd)
        out.append(Case('laps-two' + suffix, concatenate([lap1, lap2], None), span,
                        remap(gt_sets, span, laps)))
        out.append(Case('lap-one' + suffix, lap1, span, remap(gt_sets, span, one)))
    # a detour: 30 frames of places the map has nothing of, back 10 places on
    o_store, o_start = other
    frames = list(range(w0, at)) + [None] * 30 + list(range(at + 10, w1))
    parts = [(query, range(w0, at)), (o_store, range(o_start, o_start + 30)),
             (query, range(at + 10, w1))]
    out.append(Case('detour', ref, frames, remap(gt_sets, frames, ident), at - w0,
                    at - w0 + 30, query=splice(query, parts)))
    for k in (1, 5, 15, 30):
        frames = span
        parts = [(query, range(w0, at)), (black, [0] * k), (query, range(at + k, w1))]
        out.append(Case(f'occlusion-{k}', ref, frames, remap(gt_sets, frames, ident),
                        at - w0, at - w0 + k, query=splice(query, parts)))
    return out


def first(results, gt, start: int, accepted: bool) -> int | None:
    """Frames from ``start`` to the first right match (or right acceptance)."""
    for i in range(start, len(results)):
        r = results[i]
        if r.localized and gt.correct(i, r.template) and (r.accepted or not accepted):
            return i - start
    return None


def score(case: Case, results) -> dict:
    gt = case.gt
    on = [i for i in range(len(results)) if gt.has_match(i)]
    right = [i for i in on if results[i].localized and gt.correct(i, results[i].template)]
    acc = [i for i, r in enumerate(results) if r.accepted]
    acc_right = [i for i in acc if gt.correct(i, results[i].template)]
    off_acc = [i for i in acc if not gt.has_match(i)]
    row = {'case': case.name, 'frames': len(results), 'map_templates': case.store.n_templates,
           'map_segments': len(case.store.segmentation), 'on_route_frames': len(on),
           'recall_at_1': round(len(right) / max(len(on), 1), 4),
           'n_accepted': len(acc),
           'precision_accepted': round(len(acc_right) / len(acc), 4) if acc else None,
           'recall_accepted': round(len(acc_right) / max(len(on), 1), 4),
           'accepted_off_route': len(off_acc),
           'wrong_accepted': [[i, int(results[i].template)] for i in acc
                              if i not in set(acc_right)][:20],
           'status_off_route': sum(getattr(r, 'status', '') == 'off_route'
                                   for i, r in enumerate(results) if not gt.has_match(i)),
           'status_off_route_on_route': sum(getattr(r, 'status', '') == 'off_route'
                                            for i, r in enumerate(results) if gt.has_match(i))}
    if case.end is not None:
        e = case.end
        row.update(fault_start=case.start, fault_end=e,
                   to_right_match=first(results, gt, e, False),
                   to_right_accept=first(results, gt, e, True))
        stop = e + (row['to_right_accept'] if row['to_right_accept'] is not None else
                    len(results))
        row['wrong_accepted_during'] = sum(1 for i in acc if case.start <= i < stop and
                                           i not in set(acc_right))
    return row


def cold(case: Case, query, cfg) -> int | None:
    """Frames to the first right acceptance of the stretch after the fault, started by a
    fresh localizer (what a recovery is held against)."""
    e = case.end
    rows = list(range(e, min(e + COLD_FRAMES, len(case.frames))))
    res = run_on_descriptors(case.store, query.subset(np.array(rows)), cfg).results
    gt = GroundTruth([case.gt.sets[i] for i in rows])
    return first(res, gt, 0, True)


def run(ds: str, direction: str, frames: int | None, cache: Path, overrides: dict,
        only=()) -> list:
    a, b = PAIRS[ds]
    if direction == 'reverse':
        a, b = b, a
    ecfg = extractor_config(METHODS)
    ref = load_or_build(DATA / ds / a, ecfg, None, cache, None, 'reference')
    query = load_or_build(DATA / ds / b, ecfg, None, cache, None, 'query')
    gt = GroundTruth.from_csv(DATA / ds / 'ground_truth.csv', max(query.n_templates,
                                                                    ref.n_templates))
    sets = gt.sets if direction == 'forward' else invert(gt.sets, ref.n_templates)
    ods, oside, ostart = DETOUR_FROM[ds]
    other = load_or_build(DATA / ods / oside, ecfg, None, cache, None, 'query')
    from mpf_ros.core.describe.extractor import FeatureExtractor
    black = black_store(query, FeatureExtractor(ecfg))
    window = (0, query.n_templates if frames is None else min(frames, query.n_templates))
    cfg = engine_config_from_preset('robust', methods=','.join(METHODS), fusion='mpf',
                                    **overrides)
    rows = []
    for case in cases(ds, ref, query, sets, window, (other, ostart), black):
        if only and case.name not in only:
            continue
        q = case.query if case.query is not None else query.subset(
            np.array(case.frames))
        t0 = time.perf_counter()
        res = run_on_descriptors(case.store, q, cfg).results
        row = {'dataset': ds, 'direction': f'{a} -> {b}', **score(case, res)}
        if case.end is not None:
            row['cold_to_right_accept'] = cold(case, q, cfg)
        row['seconds'] = round(time.perf_counter() - t0, 1)
        rows.append(row)
        print(line(row), flush=True)
    return rows


def invert(sets, n_ref: int) -> list:
    """Ground truth of the reversed direction: reference frame -> the query frames whose set
    holds it."""
    out = [set() for _ in range(n_ref)]
    for q, s in enumerate(sets):
        for r in s:
            if r < n_ref:
                out[r].add(q)
    return [frozenset(s) for s in out]


def line(r: dict) -> str:
    p = 'null' if r['precision_accepted'] is None else f"{r['precision_accepted']:.3f}"
    s = (f"{r['dataset']} {r['direction']} {r['case']}: R@1 {r['recall_at_1']:.3f}, accepted "
         f"{r['n_accepted']} precision {p} recall {r['recall_accepted']:.3f}, off-route "
         f"accepted {r['accepted_off_route']}")
    if 'fault_end' in r:
        s += (f"; after the fault: right match {r['to_right_match']}, right acceptance "
              f"{r['to_right_accept']} (cold {r.get('cold_to_right_accept')}), wrong accepted "
              f"meanwhile {r['wrong_accepted_during']}")
    return s


def table(rows: list[dict]) -> str:
    out = ['| dataset | direction | case | R@1 | accepted | precision | recall | accepted off '
           'route | to right match | to right acceptance (cold) | wrong accepted meanwhile |',
           '|---|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        p = 'null' if r['precision_accepted'] is None else f"{r['precision_accepted']:.3f}"
        rec = '' if 'fault_end' not in r else \
            f"{r['to_right_match']} | {r['to_right_accept']} ({r.get('cold_to_right_accept')})" \
            f" | {r['wrong_accepted_during']}"
        out.append(f"| {r['dataset']} | {r['direction']} | {r['case']} | "
                   f"{r['recall_at_1']:.3f} | {r['n_accepted']} | {p} | "
                   f"{r['recall_accepted']:.3f} | {r['accepted_off_route']} | "
                   f"{rec if rec else ' | | '} |")
    return '\n'.join(out)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.fault_suite')
    p.add_argument('--datasets', default=','.join(PAIRS))
    p.add_argument('--directions', default='forward,reverse')
    p.add_argument('--nordland-frames', type=int, default=1200,
                   help='query frames of Nordland to run (from its start; 0: all 3576)')
    p.add_argument('--cache', type=Path, default=ROOT / '.mpf_cache')
    p.add_argument('--cases', default='', help='only these cases (comma-separated names)')
    p.add_argument('--out', type=Path, default=None)
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='an engine setting over the robust preset (a Python literal)')
    a = p.parse_args(argv)
    import ast
    overrides = {k: ast.literal_eval(v) for k, v in (x.split('=', 1) for x in a.set)}
    rows = []
    for ds in a.datasets.split(','):
        frames = (a.nordland_frames or None) if ds.startswith('nordland') else None
        for d in a.directions.split(','):
            rows += run(ds, d, frames, a.cache, overrides,
                        [c for c in a.cases.split(',') if c])
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({**provenance('python -m experiments.fault_suite '
                                                  + ' '.join(argv)), 'rows': rows,
                                     'table': table(rows)}, indent=1))
    print(table(rows))
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""``python -m experiments.fast_check``: the fast path and the compact map against the exact path
and the lossless map, on every development dataset in both directions, for each preset
(accuracy does not pay for the speed).

Each row is ``evaluate --reference A --query B --gt GT --preset P`` with ``--search exact``
(the reference figures), ``--search fast`` (default sizes) and ``--map-codec compact``, on two
maps: the dataset's own reference traverse (111 to 3576 templates: the default sizes of the
fast path cover much of it), and the same traverse with every frame of the *other* datasets
appended as distractors (real places the robot never visits: 4000 to 7600 templates, of
which the fast path scores about one in ten per frame). There a fast path with half the
default sizes is run too, to show the margin. The reverse direction swaps the traverses and
transposes the ground truth.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.tools.evaluate import compact_copy, pr_score, report, run_on_descriptors
from experiments.sweep import DATASETS, _pair, transpose

METRICS = ('recall_at_1', 'auc', 'recall_at_100p', 'precision_at_threshold',
           'recall_at_threshold')


HALF = {'candidates': 128, 'sample': 128, 'beam': 64, 'wide_candidates': 512}


def variants(distractors: bool) -> dict:
    """label -> (map codec, search, fast path sizes)."""
    if distractors:
        return {'exact': ('lossless', 'exact', None), 'fast': ('lossless', 'fast', {}),
                'fast half': ('lossless', 'fast', HALF),
                'compact fast': ('compact', 'fast', {})}
    return {'exact': ('lossless', 'exact', None), 'fast': ('lossless', 'fast', {}),
            'compact exact': ('compact', 'exact', None),
            'compact fast': ('compact', 'fast', {})}


def with_distractors(ref, others):
    """``ref`` with the templates of ``others`` appended (ground truth indices unchanged)."""
    import dataclasses

    import numpy as np
    desc = {m: np.concatenate([np.asarray(ref.descriptors[m])] +
                              [np.asarray(o.descriptors[m]) for o in others])
            for m in ref.methods}
    names = list(ref.names) + [f'{o.source or "other"}:{n}' for o in others for n in o.names]
    ts = np.concatenate([np.asarray(ref.timestamps)] + [np.asarray(o.timestamps)
                                                         for o in others])
    return dataclasses.replace(ref, descriptors=desc, names=names, timestamps=ts,
                               positions=None, yaw=None, frame_ids=None, thumbnails=None)


def main(args) -> int:
    data, cache = Path(args.data), Path(args.cache)
    rows = []
    pairs = {name: _pair(data, cache, name) for name in DATASETS}
    for name in args.datasets:
        a, b, gt = pairs[name]
        others = [s for other, (x, y, _) in pairs.items() if other != name for s in (x, y)]
        for direction, distractors in [(d, x) for x in (False, True)
                                       for d in ('forward', 'reverse')]:
            ref, query, g = (a, b, gt) if direction == 'forward' else \
                (b, a, transpose(gt, b.n_templates))
            if distractors:
                ref = with_distractors(ref, others)
            compact = compact_copy(ref)
            for preset in args.presets:
                cfg = engine_config_from_preset(preset)
                row = {'dataset': name, 'direction': direction, 'preset': preset,
                       'distractors': distractors, 'n_templates': ref.n_templates}
                for label, (codec, search, sizes) in variants(distractors).items():
                    t0 = time.perf_counter()
                    options = None if sizes is None else {**sizes, 'seed': args.seed}
                    out = run_on_descriptors(compact if codec == 'compact' else ref, query, cfg,
                                             search=search, fast_options=options)
                    s = report(out.results, g, 'standard', pr_score(cfg))
                    row[label] = {k: s[k] for k in METRICS}
                    row[label]['ms_per_frame'] = out.match_ms
                    row[label]['sizes'] = sizes
                    if out.active:
                        row[label]['templates_scored'] = out.active
                    print(f'{name:15s} {direction:8s} {ref.n_templates:5d} {preset:7s} '
                          f'{label:13s} ' + '  '.join(
                        f'{k} ' + ('null' if s[k] is None else f'{s[k]:.3f}')
                        for k in METRICS) +
                        f'  ({time.perf_counter() - t0:.0f} s)', flush=True)
                rows.append(row)
                if args.json:
                    Path(args.json).write_text(json.dumps({'rows': rows}, indent=1))
    worst = {}
    for row in rows:
        for label in variants(row['distractors']):
            if label == 'exact':
                continue
            for k in ('recall_at_1', 'auc', 'recall_at_100p'):
                d = row[label][k] - row['exact'][k]
                key = (row['distractors'], label, k)
                lo, hi = worst.get(key, (0.0, 0.0))
                worst[key] = (min(lo, d), max(hi, d))
    print('range of the difference to the exact path on the same map (negative = worse):')
    for (dis, label, k), (lo, hi) in sorted(worst.items()):
        print(f'  {"with distractors" if dis else "own map":16s} {label:13s} {k:15s} '
              f'{lo:+.3f} .. {hi:+.3f}')
    return 0


def _seed(text: str) -> int:
    import argparse
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f'expected a whole number >= 0, got {text!r}')
    return value


def add_arguments(p) -> None:
    p.add_argument('--data', default=str(Path(__file__).resolve().parents[2].parent / 'shared'
                                         / 'data'), help='the datasets folder (../shared/data)')
    p.add_argument('--cache', default='.mpf_cache', help='descriptor cache folder')
    p.add_argument('--datasets', nargs='+', default=list(DATASETS), choices=list(DATASETS))
    p.add_argument('--presets', type=lambda t: t.split(','), default=['paper', 'robust'])
    p.add_argument('--json', type=Path, help='write the rows as JSON')
    p.add_argument('--seed', type=_seed, default=0,
                   help="seed of the fast path's random sample (its only randomness; default "
                        "0, what the node uses): rerun with others to see how much a figure "
                        "moves with the sample alone")


if __name__ == '__main__':
    import sys

    from experiments.harness import run
    sys.exit(run('fast_check', add_arguments, main,
                 'the fast path and the compact map against the exact path on every dataset, '
                 'both directions, both presets'))

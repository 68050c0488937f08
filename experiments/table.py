"""``python -m experiments.table``: the paper's Table I rows on one dataset, as a Markdown table.

Extracts both traverses once (through ``--cache``) and runs every row with the same code path
as ``evaluate``, so each row equals ``evaluate --methods ... --fusion ...`` on the same data.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

from mpf_ros.core.config import ALL_METHODS, EngineConfig
from mpf_ros.core.eval.metrics import GroundTruth
from mpf_ros.tools.evaluate import plot_pr, report, run_on_descriptors
from mpf_ros.tools.traverse import extractor_config, load_or_build


def rows() -> list[tuple[str, str, str | None]]:
    out = [(m, 'none', None) for m in ALL_METHODS]
    out += [(','.join(c), 'none', None) for c in itertools.combinations(ALL_METHODS, 2)]
    out += [(','.join(ALL_METHODS), 'none', None), (','.join(ALL_METHODS), 'mpf', None),
            (','.join(ALL_METHODS), 'mpf-code', None), ('sad', 'none', 'seqslam')]
    return out


def load_dataset(args):
    """``(reference store, query store, ground truth)`` from --reference/--query/--gt, with the
    default extractor, through the descriptor cache; the query through the protocol's
    viewpoint shift when ``args`` has one (``ablation --query-viewpoint-shift``)."""
    from mpf_ros.tools.speed_protocol import query_transform
    ecfg = extractor_config()
    cache = Path(args.cache)
    ref = load_or_build(Path(args.reference), ecfg, None, cache, label='reference')
    transform, variant = query_transform(args)
    query = load_or_build(Path(args.query), ecfg, None, cache, label='query',
                          transform=transform, variant=variant)
    return ref, query, GroundTruth.from_csv(args.gt, query.n_templates)


def main(args) -> int:
    ref, query, gt = load_dataset(args)
    lines = ['| methods | fusion | R@1 | AUC | max F1 | R@100%P | match ms |',
             '|---|---|---|---|---|---|---|']
    curves, dump = {}, {}
    for methods, fusion, baseline in rows():
        cfg = EngineConfig(methods=methods, fusion=fusion)
        out = run_on_descriptors(ref, query, cfg, baseline)
        s = report(out.results, gt, 'standard')
        name = 'SeqSLAM' if baseline else methods.upper().replace('CNND', 'CNN-D')
        lines.append(f'| {name} | {"-" if baseline else fusion} | {s["recall_at_1"]:.2f} | '
                     f'{s["auc"]:.2f} | {s["max_f1"]:.2f} | {s["recall_at_100p"]:.2f} | '
                     f'{out.match_ms:.1f} |')
        dump[f'{name}/{fusion}'] = {k: s[k] for k in ('recall_at_1', 'auc', 'max_f1',
                                                      'recall_at_100p')}
        if baseline or fusion == 'mpf' or methods in ('cnn', 'cnn,cnnd') or \
                (fusion == 'none' and methods.count(',') == 3):
            curves[name if baseline or fusion == 'none' else f'MPF ({fusion})'] = s
        print(lines[-1], flush=True)
    print('\n'.join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(dump, indent=1))
    if args.plot:
        plot_pr(curves, Path(args.plot), args.title or Path(args.query).name)
    return 0


def add_arguments(p) -> None:
    p.add_argument('--reference', required=True)
    p.add_argument('--query', required=True)
    p.add_argument('--gt', type=Path, required=True)
    p.add_argument('--cache', default='.mpf_cache', help='descriptor cache folder')
    p.add_argument('--json', type=Path)
    p.add_argument('--plot', type=Path)
    p.add_argument('--title')


if __name__ == '__main__':
    import sys

    from experiments.harness import run
    sys.exit(run('table', add_arguments, main,
                 "the paper's Table I rows on one dataset (Markdown)"))

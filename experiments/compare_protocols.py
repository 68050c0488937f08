"""Two runs of the trust protocol side by side, run by run: what a change did to R@1, the
precision and recall of ``accepted`` and the intervals' coverage, and which runs miss the
protocol's targets (precision >= .99 where 20 or more frames were accepted; recall of
accepted no more than .05 below the earlier run's; R@1 no lower).

    python -m experiments.compare_protocols BEFORE.json [MORE_BEFORE.json ...]
        --after results/trust/protocol.json [--out results/trust/against_before.json]

Runs are matched on dataset, direction, shift, stride, profile and preset (robust only); a
later file among the BEFORE ones fills runs the earlier ones lack.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mpf_ros.core.eval.metrics import precision_text
from mpf_ros.tools.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]
MIN_ACCEPTED = 20
PRECISION = 0.99
RECALL_DROP = 0.05


def key(r: dict) -> tuple:
    return (r['dataset'], r['direction'], float(r['shift']), int(r['stride']),
            r.get('profile') or '')


def compare(before: dict, after: list[dict]) -> list[dict]:
    rows = []
    for r in after:
        if r['preset'] != 'robust':
            continue
        b = before.get(key(r))
        p = r['precision_at_threshold'] if r['n_accepted'] else None
        row = {'run': key(r), 'after': {k: r.get(k) for k in (
            'recall_at_1', 'precision_at_threshold', 'recall_at_threshold', 'n_accepted',
            'n_accepted_wrong', 'interval_coverage')}}
        misses = []
        if p is not None and r['n_accepted'] >= MIN_ACCEPTED and p < PRECISION:
            misses.append('precision')
        if b is not None:
            row['before'] = {k: b.get(k) for k in ('recall_at_1', 'precision_at_threshold',
                                                   'recall_at_threshold', 'n_accepted',
                                                   'n_accepted_wrong')}
            if b['n_accepted'] == 0:
                row['before']['precision_at_threshold'] = None
            if r['recall_at_threshold'] < b['recall_at_threshold'] - RECALL_DROP:
                misses.append('recall')
            if r['recall_at_1'] < b['recall_at_1'] - 1e-9:
                misses.append('R@1')
        row['misses'] = misses
        rows.append(row)
    return rows


def table(rows: list[dict]) -> str:
    out = ['| dataset | direction | shift | stride or profile | R@1 before / after | precision '
           'before / after | recall before / after | accepted (wrong) after | misses |',
           '|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        ds, direction, shift, stride, profile = r['run']
        a, b = r['after'], r.get('before')
        pa = precision_text(a['precision_at_threshold'], a['n_accepted'])
        if b:
            pb = precision_text(b['precision_at_threshold'], b['n_accepted'])
            cells = (f"{b['recall_at_1']:.3f} / {a['recall_at_1']:.3f}", f'{pb} / {pa}',
                     f"{b['recall_at_threshold']:.3f} / {a['recall_at_threshold']:.3f}")
        else:
            cells = (f"- / {a['recall_at_1']:.3f}", f'- / {pa}',
                     f"- / {a['recall_at_threshold']:.3f}")
        out.append(f"| {ds} | {direction} | {shift:+g} | {profile or stride} | "
                   + ' | '.join(cells)
                   + f" | {a['n_accepted']} ({a['n_accepted_wrong']}) | "
                   f"{', '.join(r['misses']) or '-'} |")
    n = {m: sum(m in r['misses'] for r in rows) for m in ('precision', 'recall', 'R@1')}
    out.append(f"\n{len(rows)} runs: precision below {PRECISION} with {MIN_ACCEPTED} or more "
               f"accepted on {n['precision']}; recall of accepted more than {RECALL_DROP} below "
               f"before on {n['recall']}; R@1 below before on {n['R@1']}.")
    return '\n'.join(out)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.compare_protocols')
    p.add_argument('before', nargs='+', type=Path)
    p.add_argument('--after', type=Path, default=ROOT / 'results' / 'trust' / 'protocol.json')
    p.add_argument('--out', type=Path, default=None)
    a = p.parse_args(argv)
    before: dict = {}
    sources = []
    for path in a.before:
        d = json.loads(path.read_text())
        sources.append({'file': str(path), 'commit': d.get('commit'), 'date': d.get('date')})
        for r in d['rows']:
            if r['preset'] == 'robust':
                before.setdefault(key(r), r)
    after = json.loads(a.after.read_text())
    rows = compare(before, after['rows'])
    out = {**provenance('python -m experiments.compare_protocols ' + ' '.join(argv)),
           'before': sources, 'after_commit': after.get('commit'), 'rows': rows,
           'table': table(rows)}
    print(out['table'])
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())

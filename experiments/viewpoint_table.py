"""Summary and README table of ``scripts/viewpoint_shift.sh``'s evaluate runs (one JSON each,
named ``DATASET_DIR_SHIFT_SPEED.json``): ``python -m experiments.viewpoint_table OUT_DIR
[--json SUMMARY]``."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from mpf_ros.core.eval.metrics import precision_text

NAMES = {('gardens_point', 'fwd'): 'Gardens Point day -> night',
         ('gardens_point', 'rev'): 'Gardens Point night -> day',
         ('corridor', 'fwd'): 'Corridor ref -> query', ('corridor', 'rev'): 'Corridor query -> ref',
         ('nordland_64x32', 'fwd'): 'Nordland summer -> winter',
         ('nordland_64x32', 'rev'): 'Nordland winter -> summer'}
SPEEDS = {'s1': 'stride 1', 'q2': 'query stride 2', 'mixed': 'profile mixed'}
# the script's other speeds (``SPEEDS=...``): a column only when a run of it is in the folder
MORE_SPEEDS = {'q3': 'query stride 3', 'r2': 'reference stride 2', 'ramp': 'profile ramp',
               'stopgo': 'profile stop-and-go'}
KEYS = ('n_queries', 'recall_at_1', 'auc', 'recall_at_100p', 'precision_at_threshold',
        'recall_at_threshold', 'n_accepted', 'n_accepted_wrong', 'query_stride', 'speed_profile',
        'query_viewpoint_shift', 'preset')
#: kept when the run has it (evaluate JSONs from before 2026-12-20 have no breakdown)
OPTIONAL_KEYS = ('breakdown',)


def _shifts(folder: Path, prefix: str) -> list[str]:
    """The shifts of the runs named ``PREFIX<shift>_<speed>.json`` in ``folder`` (the script's
    ``SHIFTS``), each magnitude's + before its -; none when the dataset was not run."""
    found = {f.stem[len(prefix):].rsplit('_', 1)[0] for f in folder.glob(f'{prefix}*_*.json')}
    found = {sh for sh in found if _is_number(sh)}
    return sorted(found, key=lambda sh: (abs(float(sh)), float(sh) < 0))


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def summarise(folder: Path) -> tuple[list[dict], str]:
    speeds = dict(SPEEDS)
    speeds.update({sp: name for sp, name in MORE_SPEEDS.items()
                   if any(folder.glob(f'*_{sp}.json'))})
    rows, lines = [], ['| dataset, direction | shift | ' + ' | '.join(speeds.values()) + ' |',
                       '|---|---|' + '---|' * len(speeds)]
    for (ds, dr), name in NAMES.items():
        for sh in _shifts(folder, f'{ds}_{dr}_'):
            cells = []
            for sp, speed in speeds.items():
                f = folder / f'{ds}_{dr}_{sh}_{sp}.json'
                if not f.is_file():
                    cells.append('-')
                    continue
                d = json.loads(f.read_text())
                rows.append({'dataset': ds, 'direction': 'forward' if dr == 'fwd' else 'reverse',
                             'shift': float(sh), 'speed': speed, 'reference': d['reference'],
                             'query': d['query'], **{k: d[k] for k in KEYS},
                             **{k: d[k] for k in OPTIONAL_KEYS if k in d}})
                cells.append(f"{d['recall_at_1']:.2f} / "
                             f"{precision_text(d['precision_at_threshold'], d['n_accepted'])} "
                             f"({d['n_accepted']}, {d['n_accepted_wrong']})")
            sign = '+' if not sh.startswith('-') else ''
            lines.append(f'| {name} | {sign}{sh} | ' + ' | '.join(cells) + ' |')
    return rows, '\n'.join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument('folder', type=Path)
    p.add_argument('--json', type=Path, help='write the summary JSON')
    args = p.parse_args(argv)
    from experiments.sweep import pooled_breakdown, pooled_table
    rows, table = summarise(args.folder)
    print(table)
    # where the shifted runs' R@1 and wrong acceptances fall: after a speed change or not
    pooled = pooled_breakdown(rows)
    if pooled:
        print(pooled_table(pooled))
    if args.json:
        args.json.write_text(json.dumps({
            'command': '[SPEEDS="s1 q2 mixed q3 r2 ramp stopgo"] [SHIFTS="0.15 -0.15"] '
                       '[DATASETS="gardens_point corridor nordland_64x32"] bash '
                       'scripts/viewpoint_shift.sh OUT_DIR && python -m '
                       'experiments.viewpoint_table OUT_DIR --json SUMMARY.json',
            'rows': rows, 'pooled_breakdown': pooled}, indent=1))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

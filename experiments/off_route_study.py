"""Which off-route level (``EngineConfig.off_route_level``), chosen leave-one-dataset-out.

Reads the fault suite's runs at several levels (``python -m experiments.fault_suite --set
off_route_level=L --out FILE``) and scores each level
on each dataset over every case and direction: accepted and wrongly accepted frames (off
the route or not), frames whose true place is in the map, the pooled precision and recall of
``accepted``, frames accepted off the route, recoveries slower than 10 frames where the cold
start was not, and the cases that break a promise of the suite (an accepted frame off the
route, or a precision below .99 with 20 or more accepted). For each dataset held out, the
level that breaks the suite's two fault promises least often on the other two: frames
accepted off the route, and recoveries slower than 10 frames where the cold start was not
(the other broken cases, the precision of laps and kidnaps at night, do not follow the level);
among equals, the highest pooled recall of ``accepted``. The held-out dataset's figures at
that level are its held-out figures. Writes JSON with its provenance.

    python -m experiments.off_route_study --run -0.7=FILE --run -1.0=FILE ... [--out FILE]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mpf_ros.tools.provenance import provenance


def broken(r: dict) -> bool:
    p = r['precision_accepted']
    return r['accepted_off_route'] > 0 or (p is not None and r['n_accepted'] >= 20 and p < 0.99)


def wrong(r: dict) -> int:
    return round(r['n_accepted'] * (1.0 - (r['precision_accepted'] or 1.0)))


def slow(r: dict) -> bool:
    cold = r.get('cold_to_right_accept')
    return 'fault_end' in r and cold is not None and cold <= 10 and \
        (r['to_right_accept'] is None or r['to_right_accept'] > 10)


def scores(rows: list[dict]) -> dict:
    out = {}
    for ds in sorted({r['dataset'] for r in rows}):
        mine = [r for r in rows if r['dataset'] == ds]
        acc = sum(r['n_accepted'] for r in mine)
        bad = sum(wrong(r) for r in mine)
        on = sum(r['on_route_frames'] for r in mine)
        out[ds] = {'accepted': acc, 'wrong': bad, 'on_route': on,
                   'precision': round((acc - bad) / acc, 4) if acc else None,
                   'recall': round((acc - bad) / max(on, 1), 4),
                   'accepted_off_route': sum(r['accepted_off_route'] for r in mine),
                   'slow_recoveries': sum(slow(r) for r in mine),
                   'broken': sum(broken(r) for r in mine),
                   'broken_cases': [f"{r['direction']} {r['case']}" for r in mine if broken(r)],
                   'cases': len(mine)}
    return out


def pooled(s: dict, datasets) -> tuple[float, float]:
    acc = sum(s[d]['accepted'] for d in datasets)
    bad = sum(s[d]['wrong'] for d in datasets)
    on = sum(s[d]['on_route'] for d in datasets)
    return ((acc - bad) / acc if acc else 0.0), (acc - bad) / max(on, 1)


def choose(table: dict, datasets) -> str:
    def key(level):
        s = table[level]
        misses = sum(s[d]['accepted_off_route'] + s[d]['slow_recoveries'] for d in datasets)
        return (-misses, pooled(s, datasets)[1])
    return max(table, key=key)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.off_route_study')
    p.add_argument('--run', action='append', required=True, metavar='LEVEL=FILE',
                   help='the fault suite at one level (repeat for each)')
    p.add_argument('--out', type=Path, default=None)
    a = p.parse_args(argv)
    table = {}
    for item in a.run:
        level, path = item.split('=', 1)
        table[level] = scores(json.loads(Path(path).read_text())['rows'])
    datasets = sorted({ds for s in table.values() for ds in s})
    lodo = {}
    for held in datasets:
        train = [d for d in datasets if d != held]
        best = choose(table, train)
        lodo[held] = {'chosen': best, 'held_out': table[best][held]}
        p, r = pooled(table[best], train)
        h = table[best][held]
        print(f'{held} held out: level {best} (on the others: precision {p:.4f}, recall '
              f"{r:.3f}); held out: precision {h['precision']}, recall {h['recall']:.3f}, "
              f"off-route accepted {h['accepted_off_route']}, slow recoveries "
              f"{h['slow_recoveries']}")
    overall = choose(table, datasets)
    for level, s in table.items():
        print(f'level {level}: ' + '; '.join(
            f"{d} precision {s[d]['precision']} recall {s[d]['recall']:.3f} off-route "
            f"accepted {s[d]['accepted_off_route']} slow recoveries {s[d]['slow_recoveries']}"
            for d in datasets))
    print(f'on all three datasets: level {overall}')
    lines = ['| level | ' + ' | '.join(f'{d}: precision / recall of accepted, accepted off '
                                       'the route, slow recoveries' for d in datasets) + ' |',
             '|---' * (len(datasets) + 1) + '|']
    for level, s in table.items():
        lines.append(f'| {level} | ' + ' | '.join(
            f"{s[d]['precision']:.4f} / {s[d]['recall']:.3f}, {s[d]['accepted_off_route']}, "
            f"{s[d]['slow_recoveries']}" for d in datasets) + ' |')
    lines += ['', 'Leave-one-dataset-out: ' + ', '.join(
        f"held out {d}: level {v['chosen']} (held out: precision {v['held_out']['precision']}"
        f", recall {v['held_out']['recall']:.3f}, {v['held_out']['accepted_off_route']} "
        f"accepted off the route)" for d, v in lodo.items()) + f'; on all three: {overall}.']
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({**provenance('python -m experiments.off_route_study '
                                                  + ' '.join(argv)), 'levels': table,
                                     'leave_one_dataset_out': lodo, 'all_datasets': overall,
                                     'table': '\n'.join(lines)},
                                    indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())

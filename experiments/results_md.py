"""docs/results.md from results/: every result file that carries a table, with its
provenance (command, commit, date, machine); and the README's results table (between its
``results:begin`` / ``results:end`` markers) from results/trust/protocol.json.
``python -m experiments.results_md``."""
from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

TITLES = {'trust/protocol.json': 'The robust preset on the development data, verified and not '
                                 '(in-sample)',
          'trust/against_before.json': 'The protocol run by run against the code before '
                                       'the one decision (verified shifts within the '
                                       'tolerance, intervals)',
          'trust/interval_study.json': 'The interval\'s temperature, leave-one-dataset-out',
          'trust/map_subset.json': 'Decisions far from a stretch taken out of the map',
          'trust/off_route_against_before.json': 'The protocol run by run against the code '
                                                 'before segments and the off-route state',
          'faults/faults.json': 'The faults a robot meets: holes, kidnaps, laps, a detour, '
                                'occlusions, a camera restart (in-sample)',
          'faults/off_route_study.json': 'The off-route level, leave-one-dataset-out',
          'faults/appearance_steps.json': 'Can appearance alone tell a hole in the map?',
          'verification/study.json': 'How verification\'s decision constants were chosen',
          'verification/agreement.json': 'Verification with the newest frame\'s agreement',
          'confidence/study.json': 'Self-calibrating acceptance statistics, leave-one-dataset-out',
          'descriptors/study.json': 'Better CNN descriptors, leave-one-dataset-out',
          'motion/stiffness.json': 'The velocity-state model\'s stiffness, leave-one-dataset-out',
          'ablation/robust.json': 'Remove-one ablation of the robust preset (verification on)',
          'extraction/equivalence.json': 'The CNN on torch and on ONNX Runtime: the same results?',
          'bench/robust_4000_by_backend_threads1.json': 'Extraction per CNN runtime (one thread)',
          'bench/node_1000_cnn_backend_auto.json': 'The node with the CNN on ONNX Runtime',
          'bench/node_1000_cnn_backend_torch.json': 'The node with the CNN on torch'}


def study_table(d: dict) -> str:
    lines = ['| decoy quantile | margin | Gardens Point: runs < .99 / wrong / mean recall '
             '(unverified) | Corridor: runs < .99 / wrong / mean recall (unverified) |',
             '|---|---|---|---|']
    for r in d['rows']:
        cells = [f"{r[ds]['runs_below_099']} / {r[ds]['wrong']} / {r[ds]['mean_recall']:.3f} "
                 f"({r[ds]['mean_recall_unverified']:.3f})" for ds in ('gardens_point', 'corridor')]
        lines.append(f"| {r['decoy_quantile']:g} | {r['margin']:g} | " + ' | '.join(cells) + ' |')
    loo = ', '.join(f"held out {k}: margin {v['margin']:g} (trained on {v['trained_on']})"
                    for k, v in d['leave_one_dataset_out'].items())
    return '\n'.join(lines) + f'\n\nLeave-one-dataset-out: {loo}.'


GROUPS = (('stride 1', lambda r: not r.get('profile') and r['stride'] == 1 and not r['shift']),
          ('stride 1, shifted +-0.15', lambda r: not r.get('profile') and r['stride'] == 1
           and r['shift']),
          ('query stride 2, all shifts', lambda r: not r.get('profile') and r['stride'] == 2),
          ('speed profiles', lambda r: bool(r.get('profile'))))
NAMES = {'gardens_point': 'Gardens Point day/night', 'corridor': 'Corridor',
         'nordland_64x32': 'Nordland summer/winter'}


def backend_table(d: dict) -> str | None:
    """bench's extraction per CNN runtime (ms, one run, alternating rounds)."""
    by = d.get('extraction_ms_by_backend')
    if not by:
        return None
    keys = ('sad', 'hog', 'hog_by_formula', 'cnn_forward', 'all_four')
    out = ['| runtime | ' + ' | '.join(keys) + ' |', '|---' * (len(keys) + 1) + '|']
    out += [f'| {name} | ' + ' | '.join(f'{f[k]:.2f}' for k in keys) + ' |'
            for name, f in by.items()]
    if 'torch' in by and 'onnxruntime' in by:
        t, o = by['torch'], by['onnxruntime']
        before = t['all_four'] + t['hog_by_formula'] - t['hog']
        out.append(f"\nonnxruntime over torch: CNN forward {o['cnn_forward'] / t['cnn_forward']:.2f}x, "
                   f"all four {o['all_four'] / t['all_four']:.2f}x ({o['all_four'] / before:.2f}x "
                   f"torch with HOG by arctan2, as before the table lookup).")
    c = d.get('extraction_contention')
    if c:
        out.append(f"Beside {c['busy_processes']} busy process: all four {c['all_four_ms_busy']:.2f} "
                   f"ms against {c['all_four_ms_alone']:.2f} alone ({c['ratio']:.2f}x).")
    return '\n'.join(out)


def node_table(d: dict) -> str | None:
    """bench-node's node process: memory, start-up, latency, torch loaded or not."""
    if 'node_peak_rss_mb' not in d or 'torch_loaded' not in d:
        return None
    return ('| cnn_backend | torch loaded | RSS with the map (MB) | peak RSS (MB) | '
            'configure + activate (s) | latency median / p95 (ms) |\n|---|---|---|---|---|---|\n'
            f"| {d['cnn_backend']} | {d['torch_loaded']} | {d['node_rss_mb_loaded']:.0f} | "
            f"{d['node_peak_rss_mb']:.0f} | {d['configure_activate_s']:.1f} | "
            f"{d['latency_ms_median']:.1f} / {d['latency_ms_p95']:.1f} |")


def equivalence_table(d: dict) -> str | None:
    """experiments.backend_equivalence: each run's figures under both runtimes."""
    if 'descriptors' not in d or 'rows' not in d:
        return None
    a, b = d['backends'][0], d['backends'][-1]
    out = [f'| dataset | direction | preset | R@1 {a} / {b} | precision {a} / {b} | '
           f'recall {a} / {b} | frames that differ |', '|---|---|---|---|---|---|---|']
    for r in d['rows']:
        diff = '; '.join(f"{f['frame']}: template {f['template'][0]} / {f['template'][1]}, "
                         f"accepted {f['accepted'][0]} / {f['accepted'][1]}"
                         for f in r['differing_frames']) or 'none'
        out.append(f"| {r['dataset']} | {r['direction']} | {r['preset']} | "
                   + ' | '.join(f"{r[a][k]:.4f} / {r[b][k]:.4f}" for k in
                                ('recall_at_1', 'precision_at_threshold', 'recall_at_threshold'))
                   + f' | {diff} |')
    low = min(v['cnn_cosine_min'] for v in d['descriptors'].values())
    cells = min(v['cnnd_same_cell_share_min'] for v in d['descriptors'].values())
    out.append(f'\nCNN descriptors of every frame: cosine {a} / {b} at least {low:.10f}; '
               f'CNN-D: at least {cells:.3f} of the channels in the same cell on every frame.')
    return '\n'.join(out)


def _span(values) -> str:
    lo, hi = min(values), max(values)
    return f'{lo:.2f}' if f'{lo:.2f}' == f'{hi:.2f}' else f'{lo:.2f}-{hi:.2f}'


def _lowest_precision(rows) -> str:
    """The lowest precision of ``accepted`` over the runs that accepted something (it is
    undefined on a run that accepted nothing), and how many accepted nothing."""
    defined = [(r['precision_at_threshold'], r['n_accepted']) for r in rows if r['n_accepted']]
    none = len(rows) - len(defined)
    low = min(defined) if defined else None
    text = f'{low[0]:.3f} (lowest, of {low[1]} accepted)' if defined else 'null'
    return text + (f'; {none} run{"s" if none > 1 else ""} accepted nothing' if none else '')


def _coverage(rows) -> str:
    """The range of the runs' interval coverage, with the level the intervals claim."""
    cov = [r['interval_coverage'] for r in rows if r.get('interval_coverage') is not None]
    if not cov:
        return '-'
    return f"{_span(cov)} ({rows[0].get('interval_level', 0.95):.2f})"


def readme_table(d: dict) -> str:
    """The README's one table: the robust preset per dataset and kind of run (both
    directions pooled), ranges over the runs; in-sample (the preset was chosen on these
    datasets)."""
    rows = [r for r in d['rows'] if r['preset'] == 'robust']
    out = ['| dataset (in-sample) | runs | R@1 | precision of `accepted` | recall of `accepted` '
           '| interval coverage (claimed) |',
           '|---|---|---|---|---|---|']
    for ds in dict.fromkeys(r['dataset'] for r in rows):
        for label, keep in GROUPS:
            sel = [r for r in rows if r['dataset'] == ds and keep(r)]
            if not sel:
                continue
            out.append(f"| {NAMES.get(ds, ds)}, {label} | {len(sel)} | "
                       f"{_span([r['recall_at_1'] for r in sel])} | "
                       f"{_lowest_precision(sel)} | "
                       f"{_span([r['recall_at_threshold'] for r in sel])} | "
                       f"{_coverage(sel)} |")
    return '\n'.join(out) + (f"\n\nCommit {d['commit'][:10]}, {d['date'][:10]}, "
                              f"{d['machine']}.")


def write_readme_table() -> None:
    readme = ROOT / 'README.md'
    text = readme.read_text()
    begin, end = '<!-- results:begin -->', '<!-- results:end -->'
    if begin not in text or end not in text:
        return
    d = json.loads((ROOT / 'results' / 'trust' / 'protocol.json').read_text())
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    readme.write_text(f'{head}{begin}\n{readme_table(d)}\n{end}{tail}')


def main() -> int:
    out = ['# Results', '', 'Generated by `python -m experiments.results_md` from `results/`; '
           'each section names the command that made it, its commit, date and machine.', '']
    for path in sorted((ROOT / 'results').rglob('*.json')):
        rel = path.relative_to(ROOT / 'results').as_posix()
        if rel.startswith(('trust/before/', 'faults/levels/')):  # what a study reads
            continue
        d = json.loads(path.read_text())
        table = d.get('table') or (study_table(d) if 'leave_one_dataset_out' in d else None) \
            or backend_table(d) or node_table(d) or equivalence_table(d)
        if not table:
            continue
        out += [f'## {TITLES.get(rel, rel)}', '',
                f"`{d['command']}` (commit {d['commit'][:10]}{' + local changes' if d.get('dirty') else ''}, "
                f"{d['date']}, {d['machine']}; `results/{rel}`)", '', table, '']
    (ROOT / 'docs' / 'results.md').write_text('\n'.join(out))
    write_readme_table()
    return 0


if __name__ == '__main__':
    sys.exit(main())

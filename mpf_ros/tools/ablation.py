"""``python -m mpf_ros ablation``: each beyond-the-paper change alone and together, per dataset.

Every row is also an ``evaluate`` command line (printed in the table), run here on descriptors
extracted once per dataset (``--cache``), through the same code path.
"""

from __future__ import annotations

import json
from pathlib import Path

from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.tools.evaluate import plot_pr, report, run_on_descriptors

#: (label, preset, overrides, evaluate flags)
ROWS: list[tuple[str, str, dict, str]] = [
    ('paper (MPF, all four)', 'paper', {}, '--preset paper'),
    ('+ no observation floor', 'paper', {'o_thresh': 0.0}, '--o-thresh 0'),
    ('+ V_max 2', 'paper', {'v_max': 2}, '--v-max 2'),
    ('+ template standardisation', 'paper', {'template_standardise': True,
                                             'template_prior': 100.0},
     '--template-standardise --template-prior 100'),
    ('+ sequence quality', 'paper', {'quality_measure': 'sequence'},
     '--quality-measure sequence'),
    ('+ step penalty 0.5', 'paper', {'step_penalty': 0.5}, '--step-penalty 0.5'),
    ('+ weighted fusion (not kept)', 'paper', {'fusion': 'weighted'}, '--fusion weighted'),
    ('+ local contrast 10 (not kept)', 'paper', {'contrast_window': 10}, '--contrast-window 10'),
    ('+ robust normalisation (not kept)', 'paper', {'normalisation': 'robust'},
     '--normalisation robust'),
    ('**robust preset** (the five kept)', 'robust', {}, '--preset robust'),
    ('robust without no-floor', 'robust', {'o_thresh': 0.5}, '--preset robust --o-thresh 0.5'),
    ('robust without V_max 2', 'robust', {'v_max': 5}, '--preset robust --v-max 5'),
    ('robust without template standardisation', 'robust', {'template_standardise': False},
     '--preset robust --no-template-standardise'),
    ('robust without sequence quality', 'robust', {'quality_measure': 'path'},
     '--preset robust --quality-measure path'),
    ('robust without step penalty', 'robust', {'step_penalty': 0.0},
     '--preset robust --step-penalty 0'),
    ('robust + weighted fusion', 'robust', {'fusion': 'weighted'},
     '--preset robust --fusion weighted'),
]


def main(args) -> int:
    from mpf_ros.tools.table import load_dataset
    ref, query, gt = load_dataset(args)
    results, curves = {}, {}
    for label, preset, overrides, flags in ROWS:
        cfg = engine_config_from_preset(preset, **overrides)
        out = run_on_descriptors(ref, query, cfg)
        s = report(out.results, gt, 'standard')
        results[label] = {'flags': flags, 'match_ms': out.match_ms,
                          **{k: s[k] for k in ('recall_at_1', 'auc', 'max_f1',
                                               'recall_at_100p')}}
        print(f'{label:45s} {s["recall_at_1"]:.2f} / {s["auc"]:.2f} / {s["max_f1"]:.2f} / '
              f'{s["recall_at_100p"]:.2f}   {out.match_ms:.1f} ms', flush=True)
        if label.startswith('paper'):
            curves['MPF, paper preset'] = s
        if preset == 'robust' and not overrides:
            curves['MPF, robust preset'] = s
    base = run_on_descriptors(ref, query, engine_config_from_preset('paper', methods='sad'),
                              baseline='seqslam')
    s = report(base.results, gt, 'standard')
    curves['SeqSLAM'] = s
    results['SeqSLAM'] = {'flags': '--baseline seqslam', 'match_ms': base.match_ms,
                          **{k: s[k] for k in ('recall_at_1', 'auc', 'max_f1',
                                               'recall_at_100p')}}
    print(f'{"SeqSLAM":45s} {s["recall_at_1"]:.2f} / {s["auc"]:.2f} / {s["max_f1"]:.2f} / '
          f'{s["recall_at_100p"]:.2f}')
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.plot:
        plot_pr(curves, Path(args.plot), args.title or Path(args.query).name)
    return 0


def add_arguments(p) -> None:
    from mpf_ros.tools.table import add_arguments as table_arguments
    table_arguments(p)

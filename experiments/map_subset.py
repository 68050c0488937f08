"""Does a decision near the robot change when the map changes far away?

For each development pair (reference -> query, stride 1, the robust preset), the query is run
against the whole map and against the map with a stretch of ``--length`` templates taken out
(at several places along the route). A frame whose true place is at least ``--far`` templates
from the stretch should be decided the same way on both maps: the same template (in the whole
map's numbering) and the same ``accepted``. Prints, and writes as JSON with its provenance,
how many such frames changed.

    python -m experiments.map_subset [--datasets gardens_point,corridor] [--length 40]
        [--far 20] [--out results/trust/map_subset.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mpf_ros.core.config import engine_config_from_preset
from mpf_ros.core.decide.verify import Verifier
from mpf_ros.core.eval.metrics import GroundTruth, true_place
from mpf_ros.tools.evaluate import run_on_descriptors
from mpf_ros.tools.provenance import provenance
from mpf_ros.tools.traverse import extractor_config, load_or_build

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / 'shared' / 'data'
PAIRS = {'gardens_point': ('day_right', 'night_right'), 'corridor': ('ref', 'query'),
         'nordland_64x32': ('summer', 'winter')}
METHODS = ('sad', 'hog', 'cnn', 'cnnd')


def decisions(ref, query, cfg, keep: np.ndarray) -> tuple[list, list, list]:
    """``(template in the whole map's numbering, accepted)`` of every query frame, run
    against the templates ``keep`` of ``ref`` (-1: not localized): as published, and as the
    engine had it before verification; and the engine's paths (in the subset's numbering)."""
    out = run_on_descriptors(ref.subset(keep), query, cfg)
    plain = out.unverified or out.results

    def of(results):
        return [(int(keep[r.template]) if r.localized else -1, bool(r.accepted))
                for r in results]
    return of(out.results), of(plain), [list(r.path) for r in plain]


def verifier_changes(ref, query, paths, s: int, length: int, frames) -> int:
    """The frames of ``frames`` whose verdict (verified, shift) differs between the verifier
    on the whole map and on the map without templates ``s .. s + length - 1``, both fed the
    same engine paths (the whole map's, renumbered; a path through the stretch loses the
    templates there): the null's own dependence on the map, without the engine's."""
    cells = ref.verification.projected()
    whole, part = Verifier(cells), Verifier(cells.subset(
        np.concatenate([np.arange(0, s), np.arange(s + length, ref.n_templates)])))
    changed = 0
    want = set(frames)
    for i, path in enumerate(paths):
        cells = query.verification.channel_rows(i)
        a = whole.step(cells, path)
        b = part.step(cells, [k if k < s else k - length for k in path
                              if not s <= k < s + length])
        if i in want:
            va = None if a is None else (a.verified, a.shift)
            vb = None if b is None else (b.verified, b.shift)
            changed += va != vb
    return changed


def compare(ds: str, length: int, far: int, cache: Path, starts=None,
            overrides: dict | None = None) -> list[dict]:
    a, b = PAIRS[ds]
    ecfg = extractor_config(METHODS)
    ref = load_or_build(DATA / ds / a, ecfg, None, cache, None, 'reference')
    query = load_or_build(DATA / ds / b, ecfg, None, cache, None, 'query')
    gt = GroundTruth.from_csv(DATA / ds / 'ground_truth.csv', query.n_templates)
    cfg = engine_config_from_preset('robust', methods=','.join(METHODS), fusion='mpf',
                                    **(overrides or {}))
    n = ref.n_templates
    whole, whole_u, paths = decisions(ref, query, cfg, np.arange(n))
    rows = []
    for s in (starts or (n // 4, n // 2, (3 * n) // 4 - length)):
        keep = np.concatenate([np.arange(0, s), np.arange(s + length, n)])
        part, part_u, _ = decisions(ref, query, cfg, keep)
        frames = [i for i in range(len(whole)) if (t := true_place(gt, i)) is not None
                  and (t < s - far or t >= s + length + far)]
        before = [i for i in frames if true_place(gt, i) < s]
        changed = [i for i in frames if whole[i] != part[i]]
        flipped = [i for i in frames if whole[i][1] != part[i][1]]
        engine = [i for i in frames if whole_u[i] != part_u[i]]
        engine_before = [i for i in before if whole_u[i] != part_u[i]]
        changed_before = [i for i in before if whole[i] != part[i]]
        acc_w = sum(whole[i][1] for i in frames)
        acc_p = sum(part[i][1] for i in frames)
        null = verifier_changes(ref, query, paths, s, length, frames)
        rows.append({'dataset': ds, 'n_verdict_changed_same_paths': null, 'direction': f'{a} -> {b}', 'removed': [s, s + length - 1],
                     'far': far, 'n_far_frames': len(frames), 'n_changed': len(changed),
                     'n_accepted_changed': len(flipped), 'n_engine_changed': len(engine),
                     'n_before': len(before), 'n_changed_before': len(changed_before),
                     'n_engine_changed_before': len(engine_before),
                     'n_accepted_whole': acc_w, 'n_accepted_part': acc_p,
                     'changed_frames': changed[:50]})
        print(f'{ds} removed {s}..{s + length - 1}: {len(changed)} of {len(frames)} far '
              f'frames changed, accepted flag on {len(flipped)} (accepted {acc_w} -> {acc_p}); '
              f'before verification {len(engine)}; of the {len(before)} before the hole: '
              f'{len(changed_before)} ({len(engine_before)} before verification); verdicts '
              f'on the same paths: {null} changed', flush=True)
    return rows


def table(rows: list[dict]) -> str:
    out = ['| dataset | removed | frames far from it | changed (template or accepted) | '
           'accepted flag changed | accepted, whole map / without the stretch | before the '
           'stretch: frames / changed / changed before verification | verdicts on the same '
           'paths changed |', '|---|---|---|---|---|---|---|---|']
    for r in rows:
        out.append(f"| {r['dataset']} | {r['removed'][0]}..{r['removed'][1]} | "
                   f"{r['n_far_frames']} | {r['n_changed']} | {r['n_accepted_changed']} | "
                   f"{r['n_accepted_whole']} / {r['n_accepted_part']} | {r['n_before']} / "
                   f"{r['n_changed_before']} / {r['n_engine_changed_before']} | "
                   f"{r['n_verdict_changed_same_paths']} |")
    return '\n'.join(out)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.map_subset')
    p.add_argument('--datasets', default='gardens_point,corridor')
    p.add_argument('--length', type=int, default=40)
    p.add_argument('--far', type=int, default=20)
    p.add_argument('--cache', type=Path, default=ROOT / '.mpf_cache')
    p.add_argument('--out', type=Path, default=None)
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='an engine setting over the robust preset (a Python literal)')
    a = p.parse_args(argv)
    import ast
    overrides = {k: ast.literal_eval(v) for k, v in (x.split('=', 1) for x in a.set)}
    rows = [r for ds in a.datasets.split(',')
            for r in compare(ds, a.length, a.far, a.cache, overrides=overrides)]
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({**provenance('python -m experiments.map_subset '
                                                  + ' '.join(argv)), 'rows': rows,
                                     'table': table(rows)}, indent=1))
    print(table(rows))
    return 0


if __name__ == '__main__':
    sys.exit(main())

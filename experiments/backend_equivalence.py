"""Do the CNN runtimes give the same results? Every development dataset, both directions, the
paper and the robust preset, extracted afresh with each runtime (its own descriptor cache) and
evaluated; then, per run, R@1 and the precision and recall of ``accepted`` side by side, the
frames whose matched template or ``accepted`` differ, and per frame the cosine between the two
runtimes' CNN descriptors (and the share of CNN-D channels whose argmax cell agrees).

    python -m experiments.backend_equivalence [--backends torch,onnxruntime]
        [--workdir /tmp/mpf_equivalence] [--out results/extraction/equivalence.json]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from experiments.trust_protocol import provenance
from mpf_ros.core.eval.metrics import precision_text

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / 'shared' / 'data'
PAIRS = {'gardens_point': ('day_right', 'night_right'), 'corridor': ('ref', 'query'),
         'nordland_64x32': ('summer', 'winter')}
KEYS = ('recall_at_1', 'precision_at_threshold', 'recall_at_threshold', 'n_accepted')


def evaluate(ds, ref, query, preset, backend, cache: Path, out: Path, timeout: float) -> dict:
    cmd = [sys.executable, '-m', 'mpf_ros', 'evaluate', '--reference', str(DATA / ds / ref),
           '--query', str(DATA / ds / query), '--gt', str(DATA / ds / 'ground_truth.csv'),
           '--preset', preset, '--cnn-backend', backend, '--cache', str(cache),
           '--json', str(out)]
    subprocess.run(cmd, cwd=ROOT, check=True, timeout=timeout, capture_output=True)
    return json.loads(out.read_text())


def descriptor_agreement(caches: dict[str, Path], a: str, b: str) -> dict:
    """Per frame of every cached traverse: the cosine of the two runtimes' raw pooled CNN
    descriptors and the share of CNN-D channels with the same argmax cell."""
    from mpf_ros.core.map.store import TemplateStore
    out = {}
    for path in sorted(caches[a].glob('*.npz')):
        other = caches[b] / path.name
        if not other.exists():
            continue
        x, y = TemplateStore.load(path), TemplateStore.load(other)
        u = np.asarray(x.descriptors['cnn'], np.float64)
        v = np.asarray(y.descriptors['cnn'], np.float64)
        cos = (u * v).sum(axis=1) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1)
        same = np.all(np.asarray(x.descriptors['cnnd']) == np.asarray(y.descriptors['cnnd']),
                      axis=2).mean(axis=1)
        out[path.name.split('-')[0]] = {
            'frames': int(len(cos)), 'cnn_cosine_min': float(cos.min()),
            'cnn_cosine_median': float(np.median(cos)),
            'frames_below_0.9999': int((cos < 0.9999).sum()),
            'cnnd_same_cell_share_min': float(same.min()),
            'cnnd_same_cell_share_mean': float(same.mean())}
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog='python -m experiments.backend_equivalence',
                                description=__doc__.split('\n\n')[0])
    p.add_argument('--backends', default='torch,onnxruntime')
    p.add_argument('--datasets', default=','.join(PAIRS))
    p.add_argument('--presets', default='paper,robust')
    p.add_argument('--workdir', type=Path, default=Path('/tmp/mpf_equivalence'))
    p.add_argument('--out', type=Path,
                   default=ROOT / 'results' / 'extraction' / 'equivalence.json')
    p.add_argument('--timeout', type=float, default=3600.0, help='seconds per run')
    a = p.parse_args(argv)
    backends = a.backends.split(',')
    caches = {b: a.workdir / 'cache' / b for b in backends}
    t0 = time.time()
    rows = []
    for ds in a.datasets.split(','):
        for direction in ('fwd', 'rev'):
            r, q = PAIRS[ds] if direction == 'fwd' else PAIRS[ds][::-1]
            for preset in a.presets.split(','):
                runs = {b: evaluate(ds, r, q, preset, b, caches[b],
                                    a.workdir / f'{ds}_{direction}_{preset}_{b}.json',
                                    a.timeout) for b in backends}
                base, new = runs[backends[0]], runs[backends[-1]]
                differ = [{'frame': x['frame'], 'template': [x['template'], y['template']],
                           'accepted': [x['accepted'], y['accepted']]}
                          for x, y in zip(base['matches'], new['matches'])
                          if (x['template'], x['accepted']) != (y['template'], y['accepted'])]
                row = {'dataset': ds, 'direction': f'{r} -> {q}', 'preset': preset,
                       **{b: {k: runs[b][k] for k in KEYS} for b in backends},
                       'largest_difference': max(abs(base[k] - new[k]) for k in KEYS[:3]),
                       'differing_frames': differ}
                rows.append(row)
                print(f"{ds} {row['direction']} {preset}: " + ', '.join(
                    f"{b} R@1 {runs[b]['recall_at_1']:.4f} P "
                    f"{precision_text(runs[b]['precision_at_threshold'], runs[b]['n_accepted'], 4)} R "
                    f"{runs[b]['recall_at_threshold']:.4f}" for b in backends)
                    + f', {len(differ)} frames differ ({time.time() - t0:.0f} s)', flush=True)
    agreement = descriptor_agreement(caches, backends[0], backends[-1])
    out = {**provenance(argv, 'backend_equivalence'), 'seconds': round(time.time() - t0),
           'backends': backends, 'rows': rows, 'descriptors': agreement,
           'largest_difference': max(r['largest_difference'] for r in rows),
           'n_differing_frames': sum(len(r['differing_frames']) for r in rows)}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1))
    print(json.dumps({k: out[k] for k in ('largest_difference', 'n_differing_frames')}))
    for name, d in agreement.items():
        print(name, d)
    return 0


if __name__ == '__main__':
    sys.exit(main())

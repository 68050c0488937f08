"""Map builds on a Dask cluster: a local 2-worker cluster gives the
single-process map byte for byte, and bad cluster values are refused before any work."""

from __future__ import annotations

import pytest

from mpf_ros.cli import main
from mpf_ros.core.errors import ConfigError
from mpf_ros.tools.cluster import parse_cluster


@pytest.mark.slow
def test_local_two_worker_cluster_builds_the_same_map_byte_for_byte(tmp_path, demo_route,
                                                                    monkeypatch):
    import cv2
    monkeypatch.setenv('SOURCE_DATE_EPOCH', '1700000000')
    (tmp_path / 'ref').mkdir()
    for i, f in enumerate(demo_route.reference[:24]):
        cv2.imwrite(str(tmp_path / 'ref' / f'{i:03d}.png'), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    single, clustered = tmp_path / 'single.npz', tmp_path / 'cluster.npz'
    assert main(['build-map', str(tmp_path / 'ref'), '-o', str(single)]) == 0
    assert main(['build-map', str(tmp_path / 'ref'), '-o', str(clustered), '--cluster',
                 'local:2']) == 0
    assert single.read_bytes() == clustered.read_bytes()


def test_bad_cluster_values_are_refused(tmp_path, capsys):
    for bad in ('local:0', 'local:x', '', 'tcp://a b'):
        with pytest.raises(ConfigError, match='--cluster'):
            parse_cluster(bad)
    assert parse_cluster('local:3') == ('local', 3)
    assert parse_cluster('tcp://10.0.0.5:8786') == ('address', 'tcp://10.0.0.5:8786')
    assert main(['build-map', str(tmp_path), '-o', str(tmp_path / 'm.npz'), '--cluster',
                 'local:0']) == 2
    assert 'local:N' in capsys.readouterr().err


@pytest.mark.slow
def test_sweep_on_a_local_cluster_gives_the_same_rows(tmp_path):
    import json
    from pathlib import Path
    data = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'
    if not (data / 'corridor').is_dir():
        pytest.skip('../shared/data/corridor is not here')
    from experiments import sweep
    from experiments.harness import run
    args = ['--data', str(data), '--datasets', 'corridor', '--speeds',
            'stride 1,profile mixed', '--presets', 'paper,robust', '--cache',
            str(tmp_path / 'cache')]
    for extra, out in (([], 'one.json'), (['--cluster', 'local:2'], 'two.json')):
        assert run('sweep', sweep.add_arguments, sweep.main, '',
                   args + extra + ['--json', str(tmp_path / out)]) == 0

    def rows(name):
        return [{k: v for k, v in r.items() if k != 'engine_ms'}
                for r in json.loads((tmp_path / name).read_text())['rows']]
    assert rows('one.json') == rows('two.json') and len(rows('one.json')) == 8


@pytest.mark.slow
def test_ablation_on_a_local_cluster_gives_the_same_rows(tmp_path):
    import json
    from pathlib import Path
    data = Path(__file__).resolve().parents[1].parent / 'shared' / 'data' / 'corridor'
    if not data.is_dir():
        pytest.skip('../shared/data/corridor is not here')
    from experiments import ablation
    from experiments.harness import run
    args = ['--reference', str(data / 'ref'), '--query', str(data / 'query'),
            '--gt', str(data / 'ground_truth.csv'), '--cache', str(tmp_path / 'cache')]
    for extra, out in (([], 'one.json'), (['--cluster', 'local:2'], 'two.json')):
        assert run('ablation', ablation.add_arguments, ablation.main, '',
                   args + extra + ['--json', str(tmp_path / out)]) == 0

    def rows(name):
        return {label: {k: v for k, v in r.items() if not k.endswith('_ms')}
                for label, r in json.loads((tmp_path / name).read_text()).items()}
    assert rows('one.json') == rows('two.json') and len(rows('one.json')) >= 20

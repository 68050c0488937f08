"""The bundled network on an inference runtime (``core/describe/runtime.py``): its ONNX export,
cached by hash and made again when stale or corrupt; the fall-back to torch when a runtime is
missing; and the same descriptors as torch's on real frames."""

from __future__ import annotations

import json
import logging
import sys

import numpy as np
import pytest

from mpf_ros.core.config import CNNConfig, ExtractorConfig
from mpf_ros.core.describe import runtime
from mpf_ros.core.describe.backbones import bundled_trunk, bundled_weights, load_backbone
from mpf_ros.core.describe.extractor import FeatureExtractor

LAYER, TAP, SIZE = 12, 9, (224, 224)


@pytest.fixture()
def export(tmp_path):
    """``(make, calls)``: ``make()`` returns the export's path in ``tmp_path``; ``calls`` counts
    the exports that building the torch trunk for it started."""
    path, sha = bundled_weights()
    calls = []

    def trunk():
        calls.append(1)
        return bundled_trunk(path, LAYER, TAP)

    def make():
        return runtime.exported_trunk(trunk, sha, LAYER, TAP, SIZE, folder=tmp_path)
    return make, calls


def test_the_export_is_cached_by_hash_and_made_once(export):
    make, calls = export
    first = make()
    assert first.is_file() and len(calls) == 1
    record = json.loads(first.with_suffix('.json').read_text())
    _, sha = bundled_weights()
    assert sha[:16] in first.name and record['weights_sha256'] == sha
    assert record['layer'] == LAYER and record['cells_block'] == TAP
    assert make() == first and len(calls) == 1  # the cached file, no second export


@pytest.mark.parametrize('damage', ['truncated', 'flipped', 'no record', 'other torch'])
def test_a_stale_or_corrupt_export_is_made_again_never_used(export, damage, caplog):
    make, calls = export
    path = make()
    data = path.read_bytes()
    if damage == 'truncated':
        path.write_bytes(data[:len(data) // 2])
    elif damage == 'flipped':
        path.write_bytes(data[:1000] + bytes([data[1000] ^ 0xFF]) + data[1001:])
    elif damage == 'no record':
        path.with_suffix('.json').unlink()
    else:
        rec = json.loads(path.with_suffix('.json').read_text())
        rec['torch'] = '0.0.1'
        path.with_suffix('.json').write_text(json.dumps(rec))
    with caplog.at_level(logging.WARNING, logger='mpf_ros'):
        again = make()
    assert again == path and len(calls) == 2
    assert runtime.stale_reason(path, {}) is None
    reason = {'truncated': 'do not match its recorded SHA-256',
              'flipped': 'do not match its recorded SHA-256',
              'no record': 'record is missing', 'other torch': "made for torch '0.0.1'"}[damage]
    assert reason in caplog.text and 'making it again' in caplog.text


@pytest.mark.parametrize('missing', ['onnxruntime', 'openvino'])
def test_a_missing_runtime_falls_back_to_torch_with_a_log_line(missing, monkeypatch, caplog,
                                                               tmp_path):
    monkeypatch.setitem(sys.modules, missing, None)  # import raises ImportError
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path))
    assert not runtime.installed(missing)
    with caplog.at_level(logging.INFO, logger='mpf_ros'):
        backbone = load_backbone(CNNConfig(runtime=missing, threads=3), TAP)
    assert backbone.runtime == 'torch'
    assert f'cannot run on {missing} (the package {missing} is not installed); falling back ' \
        'to torch' in caplog.text
    assert 'on torch (cnn_backend ' + missing in caplog.text


def test_auto_takes_the_first_installed_runtime_and_torch_on_cuda(monkeypatch):
    assert runtime.resolve('auto', 'cpu') == 'onnxruntime'  # installed by setup_venv.sh
    assert runtime.resolve('auto', 'cuda') == 'torch'
    monkeypatch.setitem(sys.modules, 'onnxruntime', None)
    assert runtime.resolve('auto', 'cpu') == 'torch'
    with pytest.raises(Exception, match='cnn_backend: expected one of'):
        runtime.resolve('tensorrt', 'cpu')


def _real_frames(per_folder: int = 3):
    from conftest import dataset_frames
    for _, rgb in dataset_frames(per_folder):
        yield rgb


def test_onnxruntime_gives_torchs_descriptors_on_real_frames(monkeypatch, tmp_path):
    """Cosine >= .9999 of the feature map and of the verification cells per frame (the
    issue's bar; 1 - 1e-7 measured), and CNN-D's argmax cell the same for nearly every
    channel (a tie between two cells may go either way)."""
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path))
    cfg = ExtractorConfig()
    ex = {r: FeatureExtractor(ExtractorConfig(cnn=CNNConfig(runtime=r, threads=1)))
          for r in ('torch', 'onnxruntime')}
    assert ex['torch'].backbone.runtime == 'torch'
    assert ex['onnxruntime'].backbone.runtime == 'onnxruntime'
    assert ex['torch'].network_identity() == ex['onnxruntime'].network_identity()
    same, channels, n = 0, 0, 0
    for rgb in _real_frames():
        a, b = (ex[r].extract(rgb) for r in ('torch', 'onnxruntime'))
        for key in ('cnn', 'cells'):
            x, y = a[key].ravel().astype(np.float64), b[key].ravel().astype(np.float64)
            assert x @ y / np.linalg.norm(x) / np.linalg.norm(y) >= 0.9999
        np.testing.assert_array_equal(a['sad'], b['sad'])
        np.testing.assert_array_equal(a['hog'], b['hog'])
        same += int(np.all(a['cnnd'] == b['cnnd'], axis=1).sum())
        channels += a['cnnd'].shape[0]
        n += 1
    assert n >= 18 and cfg.methods == ('sad', 'hog', 'cnn', 'cnnd')
    assert same >= 0.99 * channels


@pytest.mark.slow
def test_bench_reports_each_method_per_backend_side_by_side(tmp_path):
    """``bench --json``: today's keys, and ``extraction_ms_by_backend`` with sad, hog,
    cnn_forward and all_four for torch and onnxruntime, timed in the same run, and the
    extraction beside one busy process."""
    import subprocess
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, '-m', 'mpf_ros', 'bench', '--n', '200', '--repeat', '6',
                          '--search', 'exact', '--threads', '1', '--contention', '1',
                          '--json', str(tmp_path / 'b.json')],
                         cwd=root, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    rep = json.loads((tmp_path / 'b.json').read_text())
    assert {'sad', 'hog', 'cnn_forward', 'all_four'} <= set(rep['extraction_ms'])
    assert rep['cnn_backend'] == 'onnxruntime'
    by = rep['extraction_ms_by_backend']
    assert {'torch', 'onnxruntime'} <= set(by)
    for figures in by.values():
        assert {'sad', 'hog', 'cnn_forward', 'all_four'} <= set(figures)
        assert all(v > 0 for v in figures.values())
    assert rep['extraction_contention']['busy_processes'] == 1
    assert rep['extraction_contention']['all_four_ms_busy'] > 0
    assert 'onnxruntime over torch: cnn_forward' in out.stdout


def test_a_localizer_asked_for_a_missing_runtime_matches_on_torch(monkeypatch, demo_stores):
    """``runtime='onnxruntime'`` where it is not installed: the CNN falls back to torch, and
    so do the HOG and CNN products (ONNX Runtime's would not import)."""
    from mpf_ros.core.config import engine_config_from_preset
    from mpf_ros.core.localizer import Localizer
    ref, query = demo_stores
    monkeypatch.setitem(sys.modules, 'onnxruntime', None)
    loc = Localizer(ref, engine_config_from_preset('robust'), load_extractor=False,
                    runtime='onnxruntime')
    assert loc.products == 'torch'
    out = loc.process_descriptors({m: query.descriptors[m][0] for m in loc.methods})
    assert out.frame == 0

"""The bundled network on an inference runtime: the EfficientNet-Lite0 trunk that the CNN
methods use, exported once to ONNX and run by ONNX Runtime (CPU provider) or OpenVINO.

The export is derived from the bundled torch weights (nothing is committed or downloaded):
made with ``torch.onnx.export`` on first use and kept under ``$XDG_CACHE_HOME/mpf_ros/onnx``
(``~/.cache/mpf_ros/onnx``) in a file whose name carries the weights' SHA-256, the block and
the input size, beside a JSON record of the file's own SHA-256 and of what it was made from.
A file that is missing, was made from other weights or another torch, or whose bytes no longer
hash to the record (a crash mid-write, a corrupted disk) is made again, never used silently.

A backbone built here reports the same ``identity`` and ``weights_sha256`` as the torch one:
it is the same network, so maps built on either match queries of the other.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from mpf_ros.core.config import CNN_RUNTIMES
from mpf_ros.core.errors import ModelError

_log = logging.getLogger('mpf_ros')

#: What ``cnn_backend`` may name. ``auto`` takes the first of ``PREFERENCE`` that is installed.
RUNTIMES = CNN_RUNTIMES
#: The order ``auto`` tries, fastest first as bench measured them on CPU (docs/bench.md).
PREFERENCE = ('onnxruntime', 'torch')
#: The ONNX operator set of the export (onnxruntime 1.32 and OpenVINO read it).
OPSET = 17
#: Bumped when the export itself changes (other outputs, other options): older files are
#: then made again.
EXPORT_VERSION = 1


def cache_dir() -> Path:
    base = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(base) / 'mpf_ros' / 'onnx'


def installed(runtime: str) -> bool:
    """Whether ``runtime``'s Python package imports here."""
    module = {'torch': 'torch', 'onnxruntime': 'onnxruntime', 'openvino': 'openvino'}[runtime]
    try:
        __import__(module)
    except ImportError:
        return False
    return True


def resolve(runtime: str, device: str) -> str:
    """The runtime that ``runtime`` names on ``device``: ``auto`` is the first of
    ``PREFERENCE`` that is installed (torch on CUDA: the runtimes here run on the CPU)."""
    if runtime not in RUNTIMES:
        raise ModelError(f'cnn_backend: expected one of {", ".join(RUNTIMES)}, got '
                         f'{runtime!r}')
    if device != 'cpu':
        return 'torch'
    if runtime != 'auto':
        return runtime
    return next((r for r in PREFERENCE if installed(r)), 'torch')


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file, read a MiB at a time."""
    import hashlib
    h = hashlib.sha256()
    with open(path, 'rb') as f:
        for chunk in iter(lambda: f.read(1 << 20), b''):
            h.update(chunk)
    return h.hexdigest()


def export_name(weights_sha256: str, layer: int, cells_block: int, size: tuple[int, int]) -> str:
    return (f'efficientnet-lite0-b{layer}-c{cells_block}-{size[0]}x{size[1]}-'
            f'{weights_sha256[:16]}-v{EXPORT_VERSION}.onnx')


def _record(path: Path) -> dict | None:
    try:
        return json.loads(path.with_suffix('.json').read_text())
    except (OSError, ValueError):
        return None


def stale_reason(path: Path, want: dict) -> str | None:
    """Why the export at ``path`` cannot be used for ``want`` (its record's fields), or None
    when it can."""
    if not path.is_file():
        return 'not made yet'
    rec = _record(path)
    if rec is None:
        return 'its record is missing or unreadable'
    for key, value in want.items():
        if rec.get(key) != value:
            return f'made for {key} {rec.get(key)!r}, needed {value!r}'
    if file_sha256(path) != rec.get('onnx_sha256'):
        return 'its bytes do not match its recorded SHA-256 (corrupt or partly written)'
    return None


def torch_version() -> str:
    """The installed torch's version, without importing it."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version('torch')
    except PackageNotFoundError:
        return 'none'


def exported_trunk(make_trunk, weights_sha256: str, layer: int, cells_block: int,
                   size: tuple[int, int], folder: Path | None = None) -> Path:
    """The ONNX file of the trunk that ``make_trunk()`` builds (a torch module: ``(1, 3, H, W)``
    -> the block ``layer`` feature map, and the ``cells_block`` one when >= 0): the cached one
    when it is valid (torch is then not imported), else exported now. ``size``: ``(width,
    height)`` of the input."""
    folder = cache_dir() if folder is None else Path(folder)
    path = folder / export_name(weights_sha256, layer, cells_block, size)
    want = {'weights_sha256': weights_sha256, 'layer': int(layer),
            'cells_block': int(cells_block), 'input': [int(size[0]), int(size[1])],
            'torch': torch_version(), 'opset': OPSET, 'export_version': EXPORT_VERSION}
    reason = stale_reason(path, want)
    if reason is None:
        return path
    if path.exists():
        _log.warning('ONNX export %s: %s; making it again', path, reason)
    try:
        import onnx  # noqa: F401 - torch.onnx.export needs it
    except ImportError as err:
        raise ModelError('exporting the bundled network to ONNX needs the package onnx '
                         '(scripts/setup_venv.sh installs it)') from err
    import torch
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    outputs = ['features'] + (['cells'] if cells_block >= 0 else [])
    fd, tmp = tempfile.mkstemp(prefix='.export-', suffix='.onnx', dir=folder)
    os.close(fd)
    meta_tmp = Path(tmp).with_suffix('.json')
    try:
        example = torch.zeros(1, 3, size[1], size[0])
        with torch.inference_mode(), _quiet_exporter():
            torch.onnx.export(make_trunk().eval(), (example,), tmp, input_names=['image'],
                              output_names=outputs, opset_version=OPSET, dynamo=False,
                              do_constant_folding=True)
        os.chmod(tmp, 0o644)
        rec = dict(want, onnx_sha256=file_sha256(Path(tmp)), created=time.time())
        meta_tmp.write_text(json.dumps(rec, indent=1))
        os.replace(tmp, path)  # the model first: a record never points at a missing file
        os.replace(meta_tmp, path.with_suffix('.json'))
    except Exception as err:  # noqa: BLE001 - the exporter raises many types
        for p in (Path(tmp), meta_tmp):
            p.unlink(missing_ok=True)
        raise ModelError(f'exporting the bundled network to ONNX failed: {err}') from err
    _log.info('exported the CNN trunk to %s in %.1f s', path, time.perf_counter() - t0)
    return path


@contextlib.contextmanager
def _quiet_exporter():
    """The TorchScript-based exporter's deprecation warnings off: it is what exports this
    network without onnxscript, and its warnings would only be noise."""
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        yield


class RuntimeBackbone:
    """An exported trunk run by ``runtime`` (``'onnxruntime'`` or ``'openvino'``) on the CPU
    with ``threads`` intra-op threads (0: the runtime's default). ``feature_maps`` gives the
    feature map and the verification cells' map, as the torch backbone does."""

    def __init__(self, path: Path, runtime: str, threads: int, identity: str,
                 weights_sha256: str, prepare, cells_block: int = -1) -> None:
        self.runtime = runtime
        self.identity = identity
        self.weights_sha256 = weights_sha256
        self._prepare = prepare
        if runtime == 'onnxruntime':
            self._run = self._onnxruntime(path, threads)
        elif runtime == 'openvino':
            self._run = self._openvino(path, threads)
        else:
            raise ModelError(f'runtime: expected onnxruntime or openvino, got {runtime!r}')
        outs = self._run(np.zeros(self._shape, np.float32))
        self.cells_block = int(cells_block) if len(outs) > 1 else -1
        out = outs[0]
        if out.ndim != 4 or out.shape[0] != 1:
            raise ModelError(f'{path}: expected an output of shape (1, C, H, W), got '
                             f'{out.shape}')
        self.channels = int(out.shape[1])
        self.grid = (int(out.shape[2]), int(out.shape[3]))
        if self.cells_block >= 0:
            self.cells_grid = (int(outs[1].shape[2]), int(outs[1].shape[3]))
            self.cells_channels = int(outs[1].shape[1])

    def _onnxruntime(self, path: Path, threads: int):
        import onnxruntime as ort
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.inter_op_num_threads = 1
        if threads > 0:
            opts.intra_op_num_threads = threads
        try:
            session = ort.InferenceSession(str(path), opts, providers=['CPUExecutionProvider'])
        except Exception as err:  # noqa: BLE001 - onnxruntime raises its own types
            raise ModelError(f'onnxruntime cannot load {path}: {err}') from err
        inp = session.get_inputs()[0]
        self._shape = tuple(int(v) for v in inp.shape)
        name = inp.name
        return lambda x: session.run(None, {name: x})

    def _openvino(self, path: Path, threads: int):
        import openvino as ov
        core = ov.Core()
        config = {'PERFORMANCE_HINT': 'LATENCY'}
        if threads > 0:
            config['INFERENCE_NUM_THREADS'] = int(threads)
        try:
            compiled = core.compile_model(str(path), 'CPU', config)
        except Exception as err:  # noqa: BLE001 - OpenVINO raises its own types
            raise ModelError(f'OpenVINO cannot load {path}: {err}') from err
        self._shape = tuple(int(v) for v in compiled.inputs[0].shape)
        request = compiled.create_infer_request()
        outputs = compiled.outputs

        def run(x):
            request.infer({0: x})
            return [np.asarray(request.get_tensor(o).data) for o in outputs]
        return run

    def feature_map(self, rgb: np.ndarray) -> np.ndarray:
        return self.feature_maps(rgb)[0]

    def feature_maps(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        outs = self._run(self._prepare(rgb))
        fmap = np.array(outs[0][0], dtype=np.float32)
        return fmap, (np.array(outs[1][0], dtype=np.float32) if len(outs) > 1 else None)

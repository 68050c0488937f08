"""HOG: histogram of oriented gradients of a 640x320 greyscale image, compared by cosine.

The descriptor is the Dalal-Triggs layout that ``skimage.feature.hog`` computes with
``orientations=9, pixels_per_cell=(32, 32), cells_per_block=(2, 2), block_norm='L2-Hys'``:
central-difference gradients (zero on the border), unsigned orientation in [0, 180) hard-binned
into 9 bins, per-cell mean magnitude, 2x2-cell blocks with a 1-cell stride, L2-Hys
normalisation (clip at 0.2). For 640x320 that is 9 x 19 blocks x 36 = 6156 values, float32,
ordered (block row, block col, cell row, cell col, bin). The test suite checks it against
scikit-image; this vectorised version is about ten times faster.
"""

from __future__ import annotations

import functools

import numpy as np

from mpf_ros.core.blas import one_blas_thread
from mpf_ros.core.config import HOGConfig


@functools.lru_cache(maxsize=4)
def _gradient_tables(bins: int) -> tuple[np.ndarray, np.ndarray]:
    """``(orientation bin, magnitude)`` of every central difference ``(dy, dx)`` of a uint8
    image, ``dy, dx`` in -255..255, flattened over ``(dy + 255) * 511 + dx + 255``: the
    orientation in float64 (``arctan2``, folded into [0, 180)), the magnitude
    ``sqrt(dx^2 + dy^2) / 255`` rounded once to float32. A ratio of two integers below 256 is
    never within 1e-5 of a bin edge (20k degrees: tangents that are irrational), so the bin is
    the one the float32 formula gives; the magnitude differs from it by at most one float32
    rounding (its differences were of pixels already divided by 255)."""
    d = np.arange(-255, 256, dtype=np.float64)
    dy, dx = np.meshgrid(d, d, indexing='ij')
    ori = np.degrees(np.arctan2(dy, dx)) % 180.0
    b = np.minimum((ori * (bins / 180.0)).astype(np.int32), bins - 1)
    mag = (np.sqrt(dx * dx + dy * dy) / 255.0).astype(np.float32)
    b.flags.writeable = mag.flags.writeable = False
    return b.ravel(), mag.ravel()


def gradients_by_table(grey: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """``(magnitude, orientation bin)`` of a uint8 image by table lookup (``_gradient_tables``):
    the central differences are exact integers, so two gathers replace ``arctan2`` (which
    took 6 of the 11 ms of a 640x320 HOG on the development VM; the whole descriptor now
    takes about 3)."""
    g = grey.astype(np.int32)
    idx = np.full(g.shape, 255 * 511 + 255, np.int32)  # dy = dx = 0 (the border)
    idx[1:-1, :] = (g[2:, :] - g[:-2, :] + 255) * 511 + 255
    idx[:, 1:-1] += g[:, 2:] - g[:, :-2]
    table_bins, table_mag = _gradient_tables(bins)
    return np.take(table_mag, idx), np.take(table_bins, idx)


def gradients_by_formula(grey: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """``(magnitude, orientation bin)`` of a float image, by formula."""
    img = grey.astype(np.float32)
    g_row = np.zeros_like(img)
    g_col = np.zeros_like(img)
    g_row[1:-1, :] = img[2:, :] - img[:-2, :]
    g_col[:, 1:-1] = img[:, 2:] - img[:, :-2]
    # numpy, not cv2.magnitude: OpenCV's result changes in the last bit with the number of
    # threads of the process (its SIMD chunks move), which made a map built with one torch
    # thread count differ from the same map built with another (found by the cluster build).
    mag = np.sqrt(g_col * g_col + g_row * g_row)
    ori = np.arctan2(g_row, g_col)
    ori *= np.float32(180.0 / np.pi)
    ori[ori < 0] += np.float32(180.0)
    ori[ori >= 180.0] -= np.float32(180.0)
    b = (ori * np.float32(bins / 180.0)).astype(np.int32)
    np.minimum(b, bins - 1, out=b)
    return mag, b


def hog_descriptor(grey: np.ndarray, cfg: HOGConfig) -> np.ndarray:
    """``grey``: ``(cfg.height, cfg.width)`` uint8 (intensities scaled to [0, 1]) or float ->
    ``(cfg.length,)`` float32."""
    if grey.dtype == np.uint8:
        mag, bins = gradients_by_table(grey, cfg.bins)
    else:
        mag, bins = gradients_by_formula(grey, cfg.bins)

    n_cr, n_cc = cfg.height // cfg.cell, cfg.width // cfg.cell
    h, w = n_cr * cfg.cell, n_cc * cfg.cell
    rows = (np.arange(h) // cfg.cell)[:, None]
    cols = (np.arange(w) // cfg.cell)[None, :]
    flat = ((rows * n_cc + cols) * cfg.bins + bins[:h, :w]).ravel()
    hist = np.bincount(flat, weights=mag[:h, :w].ravel(),
                       minlength=n_cr * n_cc * cfg.bins)
    hist = (hist / (cfg.cell * cfg.cell)).reshape(n_cr, n_cc, cfg.bins)

    b = cfg.block
    n_br, n_bc = n_cr - b + 1, n_cc - b + 1
    blocks = np.empty((n_br, n_bc, b, b, cfg.bins))
    for i in range(b):
        for j in range(b):
            blocks[:, :, i, j, :] = hist[i:i + n_br, j:j + n_bc, :]
    eps = 1e-5
    norm = np.sqrt((blocks ** 2).sum(axis=(2, 3, 4), keepdims=True) + eps ** 2)
    blocks = np.minimum(blocks / norm, 0.2)
    norm = np.sqrt((blocks ** 2).sum(axis=(2, 3, 4), keepdims=True) + eps ** 2)
    return (blocks / norm).astype(np.float32).ravel()


#: Maps up to this many bytes of float32 HOG are quantised in one piece (bit for bit what
#: earlier releases computed); larger ones a chunk of rows at a time.
WHOLE_BYTES = 128 * 2 ** 20


def _unit_rows(rows) -> np.ndarray:
    t = np.asarray(rows, dtype=np.float32)
    norms = np.linalg.norm(t, axis=1, keepdims=True)
    return np.ascontiguousarray(np.where(norms > 0, t / np.where(norms > 0, norms, 1), 0.0),
                                dtype=np.float32)


def quantise_templates(rows) -> tuple[np.ndarray, np.ndarray]:
    """``(codes, scales)`` of unit template rows: int8 codes ``rint(x / scale)`` with one
    scale per row (``peak / 127``), what ``torch.quantize_per_channel`` makes of them."""
    unit = _unit_rows(rows)
    peak = np.abs(unit).max(axis=1)
    scales = np.where(peak > 0, peak / 127.0, 1.0)
    codes = np.clip(np.rint(unit.astype(np.float64) / scales[:, None]), -128, 127)
    return codes.astype(np.int8), scales


def quantise_query(q: np.ndarray) -> tuple[np.ndarray, np.float32]:
    """A unit HOG query (non-negative) as uint8 codes over 0..127 and their scale, as FBGEMM's
    dynamic quantisation with a reduced range does it (``max / 127``, zero point 0, the
    values multiplied by the inverse scale and rounded half to even)."""
    scale = np.float32(float(q.max()) / 127.0) if q.max() > 0 else np.float32(0.1)
    codes = np.clip(np.rint(q * (np.float32(1.0) / scale)), 0, 127).astype(np.uint8)
    return codes, scale


class _OnnxInt8Product:
    """``codes`` ``(N, D)`` int8 times a uint8 query ``(D,)``: exact int32 sums by ONNX
    Runtime's MatMulInteger (MLAS, VNNI where the CPU has it) on one thread."""

    def __init__(self, codes: np.ndarray) -> None:
        import onnxruntime as ort
        from onnx import TensorProto, helper, numpy_helper
        n, d = codes.shape
        graph = helper.make_graph(
            [helper.make_node('MatMulInteger', ['q', 'w'], ['acc'])], 'hog_int8',
            [helper.make_tensor_value_info('q', TensorProto.UINT8, [1, d])],
            [helper.make_tensor_value_info('acc', TensorProto.INT32, [1, n])],
            [numpy_helper.from_array(np.ascontiguousarray(codes.T), 'w')])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid('', 13)])
        model.ir_version = min(model.ir_version, 9)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = 1
        self._session = ort.InferenceSession(model.SerializeToString(), opts,
                                             providers=['CPUExecutionProvider'])
        del model, graph

    def __call__(self, q_codes: np.ndarray) -> np.ndarray:
        return self._session.run(None, {'q': q_codes[None]})[0][0]


class HOGMatcher:
    """Cosine distance from one HOG descriptor to all N templates.

    ``storage='float32'`` is exact (one float32 matrix-vector product). ``storage='int8'``
    (the default) stores the unit-normalised templates as int8 with one scale per row and
    multiplies a dynamically quantised query with them: 4x less memory traffic, cosine
    within about 3e-4 of the exact value. ``products`` says what multiplies: ``'torch'``
    (FBGEMM's dynamic-quantised linear kernel, and torch.mv for float32: the CNN's own thread
    pool when the CNN runs on torch) or ``'onnxruntime'`` (MLAS's MatMulInteger on the same
    codes, the same quantisation of the query, and NumPy for float32: no torch in the
    process).
    """

    name = 'hog'

    def __init__(self, templates, storage: str = 'int8', chunk: int = 2048,
                 products: str = 'torch') -> None:
        """``templates``: ``(N, 6156)`` array, or stored descriptors read by ``chunks()``
        (``codec.StoredDescriptors``): then no float32 copy of the whole map is made."""
        from mpf_ros.core.map.codec import StoredDescriptors
        if products not in ('torch', 'onnxruntime'):
            raise ValueError(f"products: expected 'torch' or 'onnxruntime', got {products!r}")
        if hasattr(templates, 'chunks') and templates.shape[0] * templates.shape[1] * 4 <= \
                WHOLE_BYTES:
            templates = templates.array()  # small enough: decoded at once, as before
        whole = not hasattr(templates, 'chunks')
        if whole:
            templates = StoredDescriptors('hog', 'raw', {'': np.asarray(templates)},
                                          np.shape(templates))
            chunk = max(templates.shape[0], 1)
        self.storage = storage
        self.products = products
        self._n = templates.shape[0]
        if products == 'onnxruntime':
            self._init_onnxruntime(templates, storage, chunk)
            return
        import torch  # one thread pool with the CNN (see CNNMatcher)
        self._torch = torch
        if storage == 'int8' and whole:
            import warnings

            unit = _unit_rows(templates.array())
            peak = np.abs(unit).max(axis=1)
            scales = torch.from_numpy(np.where(peak > 0, peak / 127.0, 1.0)).double()
            with warnings.catch_warnings():
                warnings.simplefilter('ignore')  # quantised tensors are marked deprecated
                w = torch.quantize_per_channel(torch.from_numpy(unit), scales,
                                               torch.zeros(self._n, dtype=torch.long), 0,
                                               torch.qint8)
                self._packed = torch.ops.quantized.linear_prepack(w, None)
        elif storage == 'int8':
            import warnings

            # one packed weight per chunk of rows: never more than one chunk unpacked
            self._chunks = []
            for s, rows in templates.chunks(chunk):
                unit = _unit_rows(rows)
                peak = np.abs(unit).max(axis=1)
                sc = torch.from_numpy(np.where(peak > 0, peak / 127.0, 1.0)).double()
                with warnings.catch_warnings():
                    warnings.simplefilter('ignore')  # quantised tensors are deprecated
                    w = torch.quantize_per_channel(torch.from_numpy(unit), sc,
                                                   torch.zeros(len(rows), dtype=torch.long), 0,
                                                   torch.qint8)
                    self._chunks.append(torch.ops.quantized.linear_prepack(w, None))
                del w, unit
        else:
            unit = np.empty(templates.shape, np.float32)
            for s, rows in templates.chunks(chunk):
                unit[s:s + len(rows)] = _unit_rows(rows)
            self._t = torch.from_numpy(unit)

    def _init_onnxruntime(self, templates, storage: str, chunk: int) -> None:
        if storage == 'int8':
            codes = np.empty(templates.shape, np.int8)
            scales = np.empty(templates.shape[0], np.float64)
            for s, rows in templates.chunks(chunk):
                codes[s:s + len(rows)], scales[s:s + len(rows)] = quantise_templates(rows)
            self._scales = scales.astype(np.float32)
            self._product = _OnnxInt8Product(codes)
        else:
            self._unit = np.empty(templates.shape, np.float32)
            for s, rows in templates.chunks(chunk):
                self._unit[s:s + len(rows)] = _unit_rows(rows)

    def reset(self) -> None:
        """HOG keeps no per-traverse state."""

    def distances(self, desc: np.ndarray) -> np.ndarray:
        """``desc``: ``(6156,)`` float32 -> ``(N,)`` float64 cosine distances (1 - cos)."""
        q = np.asarray(desc, dtype=np.float32)
        qn = float(np.linalg.norm(q))
        if qn == 0:
            return np.ones(self._n)
        q = q / np.float32(qn)
        if self.products == 'onnxruntime':
            if self.storage == 'int8':
                codes, scale = quantise_query(q)
                cos = self._product(codes).astype(np.float32) * (scale * self._scales)
            else:
                with one_blas_thread():
                    cos = self._unit @ q
        elif self.storage == 'int8':
            x = self._torch.from_numpy(q)[None]
            lin = self._torch.ops.quantized.linear_dynamic
            if hasattr(self, '_chunks'):
                cos = np.concatenate([lin(x, p, True)[0].numpy() for p in self._chunks])
            else:
                cos = lin(x, self._packed, True)[0].numpy()
        else:
            cos = self._torch.mv(self._t, self._torch.from_numpy(q)).numpy()
        return 1.0 - cos.astype(np.float64)


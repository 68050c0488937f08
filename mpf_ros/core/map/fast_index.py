"""The fast path's view of a map: exact distances of one query to chosen rows of the map
(``Rows``), the coarse indices (each descriptor projected on its leading principal
components, fitted on the map: ``CoarseIndex``) and their ranking of every template in one
int8 product a frame (``Ranking``). ``core/sequence/fast.py`` says how the fast path uses
them.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from mpf_ros.core.describe.cnn import _standardise, _unit_rows
from mpf_ros.core.errors import MapCompatibilityError

_log = logging.getLogger('mpf_ros')

#: Dimensions of each coarse index (principal components of the map's descriptors).
COARSE_DIMS = 64
#: Above this many HOG values (N x 6156) the fast path reads HOG from the memory-mapped 4-bit
#: codes instead of an int8 copy in memory (1 GB: about 170 000 templates).
HOG_INT8_BUDGET = 2 ** 30
#: Rows of int8 HOG turned into float32 at a time (about 3 MB: stays in cache).
BLOCK = 128
# the sub-sample's stride of the threshold in ``top_k``
TOP_STRIDE = 32


class Rows:
    """Exact distances of one query to chosen rows of the map, per method."""

    def __init__(self, store, methods, chunk: int = 1024, state: dict | None = None) -> None:
        """``state``: the arrays ``export()`` gave for the same map (``fast_cache``), used
        instead of the passes over the map."""
        self.methods = methods
        state = state or {}
        self.n = store.n_templates
        self._sad = self._hog = self._cnn = self._cnnd = None
        import torch
        self._torch = torch
        if 'sad' in methods:
            self._sad = store.stored('sad')
        if 'hog' in methods:
            held = store.stored('hog')
            d = held.shape[1]
            import torch
            self._torch = torch
            self._hog_lut = None
            if held.encoding == 'q4' and self.n * d > HOG_INT8_BUDGET:
                # too many templates for an int8 copy in memory: decode the rows asked for
                # from the memory-mapped 4-bit codes (two table lookups a byte, OpenCV SIMD)
                levels = np.asarray(held.members['levels'], np.float32)
                b = np.arange(256)
                self._hog_lut = (levels[b & 15].reshape(1, 256), levels[b >> 4].reshape(1, 256))
                self._hog_held = held
                if 'hog_scale' in state:
                    self._hog_scale = state['hog_scale']
                else:
                    norms = np.empty(self.n, np.float32)
                    for s, rows in held.chunks(chunk):
                        norms[s:s + len(rows)] = np.linalg.norm(rows, axis=1)
                    self._hog_scale = (np.asarray(held.members['scale'], np.float32) /
                                       np.where(norms > 0, norms, 1.0)).astype(np.float32)
            elif 'hog_codes' in state:
                self._hog_codes, self._hog_scale = state['hog_codes'], state['hog_scale']
                self._hog_t = torch.from_numpy(self._hog_codes)
            else:
                self._hog_codes = np.empty((self.n, d), np.int8)
                self._hog_scale = np.empty(self.n, np.float32)
                for s, rows in held.chunks(chunk):
                    unit = _unit_rows(rows.astype(np.float32, copy=False)).astype(
                        np.float32, copy=False)
                    peak = np.abs(unit).max(axis=1)
                    scale = np.where(peak > 0, peak / 127.0, 1.0).astype(np.float32)
                    self._hog_codes[s:s + len(rows)] = np.rint(unit / scale[:, None]).astype(
                        np.int8)
                    self._hog_scale[s:s + len(rows)] = scale
                self._hog_t = torch.from_numpy(self._hog_codes)
        if 'cnn' in methods:
            held = store.stored('cnn')
            dim = held.shape[1]
            self._cnn = held
        if 'cnn' in methods and 'cnn_codes' in state:
            self._cnn_mean, self._cnn_std = state['cnn_mean'], state['cnn_std']
            self._cnn_codes, self._cnn_scale = state['cnn_codes'], state['cnn_scale']
        elif 'cnn' in methods:
            s1, s2 = np.zeros(dim), np.zeros(dim)
            for _, rows in held.chunks(chunk):
                r = rows.astype(np.float64)
                s1 += r.sum(axis=0)
                s2 += (r * r).sum(axis=0)
            self._cnn_mean = s1 / self.n
            self._cnn_std = np.sqrt(np.maximum(s2 / self.n - self._cnn_mean ** 2, 0.0))
            # the standardised unit rows, as int8 with one scale a row (1 byte a value):
            # cosine within about 1e-3, and no per-frame standardisation of the rows
            self._cnn_codes = np.empty((self.n, dim), np.int8)
            self._cnn_scale = np.empty(self.n, np.float32)
            for s, _ in held.chunks(chunk):
                unit = self.cnn_rows(slice(s, s + chunk))
                peak = np.abs(unit).max(axis=1)
                scale = np.where(peak > 0, peak / 127.0, 1.0).astype(np.float32)
                self._cnn_codes[s:s + len(unit)] = np.rint(unit / scale[:, None]).astype(np.int8)
                self._cnn_scale[s:s + len(unit)] = scale
        if 'cnnd' in methods:
            grid = store.cnnd_grid
            if grid is None:
                raise MapCompatibilityError('cnnd needs the feature-map grid size of the map')
            self._cnnd = store.stored('cnnd')
            h, w = grid
            self._grid = grid
            rr, cc = np.divmod(np.arange(h * w), w)
            channels = self._cnnd.shape[1]
            self._lut = (np.hypot(rr[:, None] - rr[None, :], cc[:, None] - cc[None, :]) /
                         channels).astype(np.float32)
            # each template's cell (row * W + col) per channel, and the channels' offsets in
            # the query's (C, H * W) table of distances
            cell_type = np.uint8 if h * w <= 256 else np.uint16 if h * w <= 65536 else np.int32
            self._cnnd_cells = np.empty((self.n, channels), cell_type)
            for s, rows in self._cnnd.chunks(chunk * 8):
                r = rows.astype(np.int64)
                self._cnnd_cells[s:s + len(r)] = r[:, :, 0] * w + r[:, :, 1]
            self._cnnd_offsets = (np.arange(channels, dtype=np.int32) * (h * w))[None, :]
            self._cnnd_table_size = channels * h * w
        self.reset()

    def export(self) -> dict[str, np.ndarray]:
        """The arrays the passes over the map computed (``state`` of a later ``Rows``)."""
        out = {}
        if 'hog' in self.methods:
            out['hog_scale'] = self._hog_scale
            if self._hog_lut is None:
                out['hog_codes'] = self._hog_codes
        if self._cnn is not None:
            out.update(cnn_mean=self._cnn_mean, cnn_std=self._cnn_std,
                       cnn_codes=self._cnn_codes, cnn_scale=self._cnn_scale)
        return out

    def reset(self) -> None:
        if self._cnn is not None:
            dim = self._cnn.shape[1]
            self._q_count, self._q_mean, self._q_m2 = 0, np.zeros(dim), np.zeros(dim)

    def cnn_rows(self, index) -> np.ndarray:
        """Standardised unit CNN descriptors of the templates ``index`` (float32)."""
        rows = self._cnn.rows(index).astype(np.float64)
        return _unit_rows(_standardise(rows, self._cnn_mean, self._cnn_std)).astype(np.float32)

    def prepare(self, desc) -> dict:
        """Per-frame query state (the CNN's running standardisation is updated here, once)."""
        out = {}
        if self._sad is not None:
            out['sad'] = np.asarray(desc['sad'], np.uint8).ravel()
        if 'hog' in self.methods:
            q = np.asarray(desc['hog'], np.float32)
            qn = float(np.linalg.norm(q))
            out['hog'] = None if qn == 0 else q / np.float32(qn)
        if self._cnn is not None:
            x = np.asarray(desc['cnn'], np.float64)
            self._q_count += 1
            delta = x - self._q_mean
            self._q_mean += delta / self._q_count
            self._q_m2 += delta * (x - self._q_mean)
            std = np.sqrt(np.maximum(self._q_m2, 0.0) / self._q_count)
            out['cnn'] = _unit_rows(_standardise(x, self._q_mean, std)).astype(np.float32)
        if self._cnnd is not None:
            pos = np.asarray(desc['cnnd'], np.int64)
            out['cnnd'] = self._lut[pos[:, 0] * self._grid[1] + pos[:, 1]]  # (C, HW)
        return out

    # per row width: whether torch._int_mm is the faster kernel on this CPU. It is 2x faster
    # than float blocks where the CPU has AVX-512 VNNI and 7x slower where it has only AVX2
    # (measured: 19.6 against 2.7 ms for 900 x 6156 on a 2-core AMD EPYC VM), so each width
    # is timed once on the first rows it meets and the faster kernel kept
    INT8_KERNEL: dict[int, bool] = {}

    def int8_dot(self, rows, qf: np.ndarray) -> np.ndarray:
        """``rows (n, D) int8 @ qf (D,) float`` as float32. The query is quantised to int8
        too (one scale) and multiplied either with torch's int8 matrix product
        (``_int_mm``) or as float blocks of rows that stay in cache, whichever ``_kernel``
        found faster here: both multiply the same integers (exact in int32, to float32
        rounding in the blocks), so the choice does not change the answers beyond that."""
        n = rows.shape[0]
        peak = float(np.abs(qf).max()) if qf.shape[0] else 0.0
        if peak == 0.0:
            return np.zeros(n, np.float32)
        qscale = peak / 127.0
        q8 = np.rint(qf / qscale).astype(np.int8)
        use_mm = n >= 17 and self._kernel(rows, q8)
        out = self._int_mm(rows, q8) if use_mm else self._float_blocks(rows, q8)
        return out * np.float32(qscale)

    def _int_mm(self, rows, q8: np.ndarray) -> np.ndarray:
        torch = self._torch
        qi = torch.zeros((q8.shape[0], 8), dtype=torch.int8)
        qi[:, 0] = torch.from_numpy(q8)
        return torch._int_mm(rows, qi)[:, 0].numpy().astype(np.float32)

    def _float_blocks(self, rows, q8: np.ndarray) -> np.ndarray:
        torch = self._torch
        qt = torch.from_numpy(q8.astype(np.float32))
        out = np.empty(rows.shape[0], np.float32)
        ot = torch.from_numpy(out)
        for a in range(0, rows.shape[0], BLOCK):  # float blocks that stay in cache
            ot[a:a + BLOCK] = torch.mv(rows[a:a + BLOCK].float(), qt)
        return out

    def _kernel(self, rows, q8: np.ndarray) -> bool:
        """Whether ``_int_mm`` is the faster kernel for rows of this width (timed once per
        width, best of three each, on the rows at hand; False where it does not run)."""
        width = int(rows.shape[1])
        known = Rows.INT8_KERNEL.get(width)
        if known is not None:
            return known
        import time
        try:
            self._int_mm(rows, q8)
        except (RuntimeError, AttributeError):
            Rows.INT8_KERNEL[width] = False
            return False
        best = {}
        for name, fn in (('mm', self._int_mm), ('blocks', self._float_blocks)):
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                fn(rows, q8)
                times.append(time.perf_counter() - t0)
            best[name] = min(times)
        Rows.INT8_KERNEL[width] = best['mm'] < best['blocks']
        return Rows.INT8_KERNEL[width]

    def distances(self, q: dict, idx: np.ndarray) -> dict[str, np.ndarray]:
        out = {}
        for m in self.methods:
            if m == 'sad':
                rows = np.ascontiguousarray(self._sad.rows(idx))
                tile = np.broadcast_to(q['sad'], rows.shape)
                diff = cv2.absdiff(rows, np.ascontiguousarray(tile))
                out[m] = cv2.reduce(diff, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel() / \
                    float(rows.shape[1])
            elif m == 'hog':
                if q['hog'] is None:
                    out[m] = np.ones(idx.shape[0])
                    continue
                torch = self._torch
                if self._hog_lut is not None:
                    codes = np.ascontiguousarray(self._hog_held.members['q4'][idx])
                    qh = q['hog']
                    even = torch.from_numpy(cv2.LUT(codes, self._hog_lut[0]))
                    odd = torch.from_numpy(cv2.LUT(codes, self._hog_lut[1]))
                    qe = np.zeros(codes.shape[1], np.float32)
                    qo = np.zeros(codes.shape[1], np.float32)
                    qe[:(qh.shape[0] + 1) // 2] = qh[0::2]
                    qo[:qh.shape[0] // 2] = qh[1::2]
                    cos = (torch.mv(even, torch.from_numpy(qe)) +
                           torch.mv(odd, torch.from_numpy(qo))).numpy() * self._hog_scale[idx]
                else:
                    rows = torch.index_select(self._hog_t, 0, torch.from_numpy(idx))
                    cos = self.int8_dot(rows, q['hog']) * self._hog_scale[idx]
                out[m] = 1.0 - cos.astype(np.float64)
            elif m == 'cnn':
                # torch, not NumPy's BLAS: a second thread pool would slow the CNN forward
                rows = torch_from(self._cnn_codes[idx])
                cos = self.int8_dot(rows, q['cnn']) * self._cnn_scale[idx]
                out[m] = 1.0 - cos.astype(np.float64)
            elif m == 'cnnd':
                cells = self._cnnd_cells[idx].astype(np.int32) + self._cnnd_offsets
                out[m] = np.take(q['cnnd'].ravel(), cells).sum(axis=1, dtype=np.float64)
        return out


class CoarseIndex:
    """Cosine in the first ``dims`` principal components of one method's descriptor (the
    standardised CNN, unit HOG), Euclidean distance there (SAD's grey levels), or for CNN-D
    its own distance, which is linear in a template's one-hot cells (``C x H*W``: each
    channel's cell of maximum activation) against the query's table of distances from its
    cells: the product in the components of the one-hot rows. A ranking of all N templates
    for the cost of an ``(N, dims)`` int8 product. The components come from a randomised SVD (range
    finder with two power iterations, fixed seed) of up to ``fit_rows`` evenly spaced
    templates: deterministic, and cheap for HOG's 6156 dimensions."""

    def __init__(self, store, rows: Rows, method: str, dims: int = COARSE_DIMS,
                 chunk: int = 4096, fit_rows: int = 4096, state: dict | None = None,
                 keep_state: bool = False) -> None:
        """``state``: what ``export()`` gave for the same map and sizes (``fast_cache``),
        used instead of the fit and the pass over the map; ``keep_state``: keep the arrays
        for ``export()``."""
        n = store.n_templates
        self.method = method
        if method == 'cnnd':  # one-hot rows are C * H * W wide (9408 at 192 x 7 x 7)
            chunk, fit_rows = min(chunk, 1024), min(fit_rows, 2048)
        self._rows = rows
        self._store = store
        self.euclid = method == 'sad'
        self.linear = method == 'cnnd'  # a distance linear in the rows: no unit rows
        self._state = None
        if state is not None:
            self._from_arrays(n, state['mean'], state['axes'], state['codes'], state['scale'],
                              state.get('half_sq'))
            return
        feat = self._features
        take = np.unique(np.linspace(0, n - 1, min(n, fit_rows)).astype(np.int64))
        x = feat(take).astype(np.float64)
        self.mean = x.mean(axis=0)
        x -= self.mean
        dims = max(1, min(dims, x.shape[1], x.shape[0]))
        rng = np.random.default_rng(0)
        q, _ = np.linalg.qr(x @ rng.standard_normal((x.shape[1], min(dims + 16, x.shape[1]))))
        for _ in range(2):
            q, _ = np.linalg.qr(x @ (x.T @ q))
        _, _, vt = np.linalg.svd(q.T @ x, full_matrices=False)
        axes = vt[:dims].T
        axes *= np.where(axes[np.abs(axes).argmax(axis=0), np.arange(dims)] < 0, -1.0, 1.0)
        self.axes = np.ascontiguousarray(axes, dtype=np.float32)
        self.codes = np.empty((n, dims), np.float32)
        mean32 = self.mean.astype(np.float32)
        # SAD is an L1 distance between raw grey levels: ranked by Euclidean distance in the
        # components (no per-row normalisation); CNN-D by the product with the query's
        # table; HOG and the CNN by cosine
        held = store.stored(method)
        for s in range(0, n, chunk):
            part = np.arange(s, min(n, s + chunk))
            c = (feat(part).astype(np.float32, copy=False) - mean32) @ self.axes
            self.codes[s:s + len(part)] = c if self.euclid or self.linear else _unit_rows(c)
            if (s // chunk) % 16 == 15:  # hand the map's pages back as the pass goes
                held.release()
        held.release()
        half_sq = None
        if self.euclid:
            half_sq = (0.5 * (self.codes.astype(np.float64) ** 2).sum(axis=1)).astype(
                np.float32)
        import warnings

        import torch
        # the ranking reads (N, dims) values a frame: int8 rows (FBGEMM, one scale a row)
        # read 4x fewer bytes than float32, and the order of the top templates is the same
        # to within the candidates' margin
        peak = np.abs(self.codes).max(axis=1)
        scale = np.where(peak > 0, peak / 127.0, 1.0)
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')  # quantised tensors are marked deprecated
            w = torch.quantize_per_channel(torch.from_numpy(self.codes),
                                           torch.from_numpy(scale).double(),
                                           torch.zeros(n, dtype=torch.long), 0, torch.qint8)
            codes = w.int_repr().numpy()
        del w
        self.codes = None  # the packed int8 copy is all the ranking needs
        self._from_arrays(n, self.mean, self.axes, codes, scale, half_sq)
        if keep_state:
            self._state = {'mean': self.mean, 'axes': self.axes, 'codes': codes,
                           'scale': scale}
            if half_sq is not None:
                self._state['half_sq'] = half_sq

    def _from_arrays(self, n: int, mean, axes, codes, scale, half_sq) -> None:
        """The ranking's state from its arrays: the int8 codes packed for FBGEMM (the same
        quantised tensor the fit made, rebuilt from its values and scales)."""

        import torch
        self._torch = torch
        self.mean = np.asarray(mean, np.float64)
        self.axes = np.ascontiguousarray(axes, dtype=np.float32)
        self._half_sq = None if half_sq is None else torch.from_numpy(
            np.ascontiguousarray(half_sq, dtype=np.float32))
        # the int8 rows and their scales, packed for FBGEMM on first use (``scores``), or
        # taken over by a ``Ranking`` that ranks several indices in one product
        self.codes8 = np.ascontiguousarray(codes, dtype=np.int8)
        self.row_scale = np.asarray(scale, np.float64)
        self._packed = None
        self._n = n
        self._axes_t = torch.from_numpy(np.ascontiguousarray(self.axes.T))

    def _pack(self) -> None:
        import warnings
        if self.codes8 is None:
            raise RuntimeError(f'coarse index {self.method}: its rows were handed to a '
                               f'Ranking; rank with Ranking.scores')
        torch = self._torch
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')  # quantised tensors are marked deprecated
            w = torch._make_per_channel_quantized_tensor(
                torch.from_numpy(self.codes8), torch.from_numpy(self.row_scale),
                torch.zeros(self._n, dtype=torch.long), 0)
            self._packed = torch.ops.quantized.linear_prepack(w, None)
        del w
        self.codes8 = None  # the packed copy is all the ranking needs

    def export(self) -> dict[str, np.ndarray]:
        """The fitted arrays (``state`` of a later index on the same map), once: the index
        stops holding them (needs ``keep_state``)."""
        if self._state is None:
            raise RuntimeError('CoarseIndex.export needs keep_state=True (and gives it once)')
        state, self._state = self._state, None
        return state

    def _features(self, idx: np.ndarray) -> np.ndarray:
        if self.method == 'cnn':
            return self._rows.cnn_rows(idx)
        if self.method == 'cnnd':  # (n, C) cells -> (n, C * H * W) one-hot rows
            cells = self._rows._cnnd_cells[idx].astype(np.int64) + self._rows._cnnd_offsets
            out = np.zeros((len(idx), self._rows._cnnd_table_size), np.float32)
            np.put_along_axis(out, cells, 1.0, axis=1)
            return out
        # not modified below: a float32 map's rows need no copy
        rows = self._store.stored(self.method).rows(idx).astype(np.float32, copy=False)
        if self.method == 'sad':
            return rows / 255.0
        return _unit_rows(rows)

    def query_feature(self, q: dict, desc) -> np.ndarray | None:
        if self.method == 'cnn':
            f = q['cnn']
        elif self.method == 'hog':
            f = q.get('hog')
            if f is None:
                return None
        elif self.method == 'cnnd':
            # distance = one-hot row . table: rank by minus the table in the components
            # (the mean row's product is the same for every template)
            table = torch_from(np.ascontiguousarray(q['cnnd'], np.float32).ravel())
            return (-self._torch.mv(self._axes_t, table).numpy()).astype(np.float32)
        else:
            f = np.asarray(desc['sad'], np.float32).ravel() / 255.0
        centred = torch_from((f - self.mean).astype(np.float32))
        c = self._torch.mv(self._axes_t, centred).numpy()
        return c.astype(np.float32) if self.euclid else _unit_rows(c).astype(np.float32)

    def scores(self, f: np.ndarray | None):
        """Similarity of every template to the query feature ``f`` (higher = closer), a
        float32 torch tensor ``(N,)``."""
        if f is None:
            return None
        if self._packed is None:
            self._pack()
        return self.finish(self._torch.ops.quantized.linear_dynamic(
            self._torch.from_numpy(f)[None], self._packed, True)[0])

    def finish(self, products):
        """The similarities from the rows' products with the query feature, in place."""
        if self.euclid:  # -|c - q|^2 / 2 up to the query's own norm
            products.sub_(self._half_sq)
        return products

    def top(self, f: np.ndarray | None, k: int) -> np.ndarray:
        return top_k(self.scores(f), k)


class Ranking:
    """Several coarse indices ranked in one int8 product: their rows side by side, ``(N,
    sum of dims)``, against a block-diagonal query (each index's feature in its own row and
    columns), so that the map's int8 codes are read in one pass instead of one per index.
    Measured on a 2-core AVX2 VM at N = 100 000 with four 64-component indices, the caches
    flushed before each call as the CNN's forward pass flushes them: 6.3 against 9.6 ms on
    one thread, 5.0 against 6.8 ms on two (``scripts/bench_ranking.py``; FBGEMM's product of
    one row is slower per byte than of four). The rows keep their own scales (applied
    after the product, a template and index at a time); each index's feature is scaled to a
    largest value of 1 first, since the product quantises its whole input with one scale,
    and the scale is applied back.
    The scores are those of ``CoarseIndex.scores`` up to the query's 7-bit quantisation step
    (at most twice as coarse for an index whose feature does not reach the shared range's
    two ends), so a ranking differs at most where two templates' scores differ by less."""

    def __init__(self, indices: list, one_product: bool = True) -> None:
        """``one_product`` False: each index ranked in its own product
        (``CoarseIndex.scores``), the way before this class, for comparison."""
        import warnings

        import torch
        self._torch = torch
        self.indices = list(indices)
        if not self.indices:
            raise ValueError('Ranking needs at least one coarse index')
        self.one_product = one_product
        if not one_product:
            for c in self.indices:
                c._pack()
            return
        n = self.indices[0]._n
        widths = [c.codes8.shape[1] for c in self.indices]
        self._cols = np.concatenate([[0], np.cumsum(widths)]).astype(np.int64)
        codes = np.concatenate([c.codes8 for c in self.indices], axis=1)
        for c in self.indices:  # the packed copy below is all the ranking needs
            c.codes8 = None
        # a template's and index's scale, applied to the product's output
        self._scale = torch.from_numpy(np.stack([c.row_scale for c in self.indices]).astype(
            np.float32))
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')  # quantised tensors are marked deprecated
            w = torch._make_per_channel_quantized_tensor(
                torch.from_numpy(codes), torch.ones(n, dtype=torch.float64),
                torch.zeros(n, dtype=torch.long), 0)
            self._packed = torch.ops.quantized.linear_prepack(w, None)
        del w, codes
        self._query = torch.zeros((len(self.indices), int(self._cols[-1])),
                                  dtype=torch.float32)

    def scores(self, features: list) -> list:
        """Each index's ``CoarseIndex.scores`` for its feature (``features`` in the order of
        ``indices``; None for an index without one this frame gives None)."""
        if not self.one_product:
            return [c.scores(f) for c, f in zip(self.indices, features)]
        torch = self._torch
        q = self._query
        peaks = np.zeros(len(self.indices), np.float32)
        for r, f in enumerate(features):
            a, b = self._cols[r], self._cols[r + 1]
            if f is None:
                q[r, a:b] = 0.0
                continue
            peak = float(np.abs(f).max()) if f.shape[0] else 0.0
            peaks[r] = peak
            if peak > 0.0:
                q[r, a:b] = torch.from_numpy(f) / peak
            else:
                q[r, a:b] = 0.0
        out = torch.ops.quantized.linear_dynamic(q, self._packed, True)
        out.mul_(self._scale)
        return [None if f is None else c.finish(out[r].mul_(float(peaks[r])))
                for r, (c, f) in enumerate(zip(self.indices, features))]


def top_k(scores, k: int, largest: bool = True) -> np.ndarray:
    """Indices of the ``k`` largest (``largest=False``: smallest) of a 1-D torch tensor or
    array of scores, in no particular order. The same set as ``torch.topk`` (up to ties):
    on a large row a threshold from a strided sub-sample (its value with about twice ``k``
    rows expected beyond it) leaves a few hundred rows, and the exact selection is made
    among them; where fewer than ``k`` pass it, the whole row is selected as before. One
    pass of a comparison instead of a selection over N (0.03 against 0.3 ms at N = 100 000
    on the 2-core development VM)."""
    if scores is None or k <= 0:
        return np.empty(0, np.int64)
    x = scores.numpy() if hasattr(scores, 'numpy') else np.asarray(scores)
    n = x.shape[0]
    if k >= n:
        return np.arange(n)
    if n >= 4096 and n >= 16 * k:
        sub = x[::TOP_STRIDE]
        r = min(sub.shape[0], -(-2 * k // TOP_STRIDE) + 2)
        if largest:
            t = np.partition(sub, sub.shape[0] - r)[sub.shape[0] - r]
            cand = np.flatnonzero(x >= t)
        else:
            t = np.partition(sub, r - 1)[r - 1]
            cand = np.flatnonzero(x <= t)
        if cand.shape[0] >= k:
            v = x[cand]
            m = v.shape[0]
            sel = np.argpartition(v, m - k)[m - k:] if largest else np.argpartition(v, k - 1)[:k]
            return cand[sel].astype(np.int64)
    if largest:
        return np.argpartition(x, n - k)[n - k:].astype(np.int64)
    return np.argpartition(x, k - 1)[:k].astype(np.int64)


def top_rows(table, k: int, largest: bool = True) -> np.ndarray:
    """``top_k`` of every row of a 2-D table, concatenated."""
    return np.concatenate([top_k(table[r], k, largest) for r in range(table.shape[0])])


def torch_from(a: np.ndarray):
    import torch
    return torch.from_numpy(np.ascontiguousarray(a))


def state_part(state: dict | None, prefix: str) -> dict | None:
    """The arrays of ``state`` under ``prefix`` (prefix removed), ``None`` without state."""
    if state is None:
        return None
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def members(idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``np.isin(idx, values)`` for a sorted, duplicate-free ``idx``: one binary search per
    value instead of a sort of both (the active set is rebuilt every frame)."""
    mask = np.zeros(idx.shape[0], bool)
    if idx.shape[0] and values.shape[0]:
        pos = np.minimum(np.searchsorted(idx, values), idx.shape[0] - 1)
        mask[pos[idx[pos] == values]] = True
    return mask

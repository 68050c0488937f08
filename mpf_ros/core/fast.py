"""The fast path for large maps: exact scores over a small set of templates per frame.

The exact path computes every method's distance to all N templates for every frame, and runs
the sequence model over all N. At 100 000 templates that is 600 MB of descriptors read per
frame. The fast path reads a few hundred templates' descriptors instead:

1. **Which templates** (``active`` set, sorted template indices), the union of
   * the ``candidates`` templates closest to the frame in coarse indices, one per
     descriptor (CNN, HOG, SAD: each projected on its first ``coarse_dims`` principal
     components, fitted on the map) and one for their sum, a share each
     (``wide_candidates`` of them while the velocity-state filter is unsure: the previous
     frame's confidence below ``WIDEN_BELOW``); every index (CNN-D's too, below) is ranked in
     one int8 product a frame (``Ranking``);
   * the places the sequence model already follows: the successors ``k .. k + v_max`` of
     the ``beam`` best templates of the previous frame (where the robot can be now);
   * a random ``sample`` of the map, a new block of a fixed random order every frame (so
     every template is visited every N / sample frames): the statistics over all N
     templates that the exact path takes from every template (each method's range for the
     observation, the frame's mean and variance for template standardisation, the rival
     mass in the confidence) are estimated from it;
   * with eq. 2's min-max normalisation (both presets; ``normalisation='robust'`` scales by
     the sample's quantile and needs no maximum), the ends of each method's range over all N
     (eq. 2 scales by the maximum, and the minimum is each method's own best): the ``EXTREMES`` templates each coarse index puts
     farthest from this frame, and CNN-D's nearest and farthest by its own coarse index
     (CNN-D's distance is linear in a template's one-hot cells, so a low-rank product ranks
     it); the ``FAR`` templates farthest from the last frame per method (the farthest
     templates stay the farthest); and the ``HUBS`` templates closest to every query on
     average (``FastEngine._note_hubs``). With the paper's floor at half of each range, a
     maximum estimated from a few hundred templates moves the floor across much of the
     map (Nordland: SAD's, the CNN's and CNN-D's maximum over the set was more than 1 % of
     the range short in 31 %, 52 % and 42 % of the frames without the ends, 2 %, 6 % and
     23 % with them).
2. **Exact distances** of every method to the active templates only (rows gathered from the
   memory-mapped map; HOG from an int8 copy in memory, 6 KB a template).
3. **The same observation, fusion and sequence model** over the active set: the velocity-state
   filter (``motion_model='speed'``, the robust preset) runs on the active states only; a
   state outside them is worth the jump from the best state, which is what the exact
   filter gives a template no path leads to. The paper's window model (``'window'``) gets
   the full emission column with every template outside the active set at the floor
   ``log eps`` per method (the value the paper's ``O_thresh`` gives every template below half
   of the range), so its Viterbi, dynamic start and quality run as on the exact path.

Template standardisation needs each template's mean and variance over all query frames, but a
template is scored only in some frames. Its statistics are taken from the frames it was scored
in for reasons that do not depend on the frame (the sample's visits, and every frame while it
is a hub: a template close to every query), as offsets from those frames' statistics over the
map; not from the frames where it was a candidate, which would bias them towards the frames
where it looked like the query (and make the right template look ordinary exactly where it
should stand out). Its mean is corrected with its coarse similarity, which the ranking gives
for every template every frame (a control variate: the part of the distance that the coarse
similarity predicts is averaged over all frames, only the rest over the visits).
``FastEngine._standardise`` has the formulas.

Everything else (normalisation, fusion rules, confidence, quality, acceptance) is the exact
path's, computed over the active set. docs/algorithm.md (the map) says when it is used and
what it costs in accuracy.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import cv2
import numpy as np

from mpf_ros.core.config import EngineConfig
from mpf_ros.core.engine import (NOT_LOCALIZED, MatchResult, MPFEngine, discounted,
                                 hindsight_evidence, localized_result, new_hindsight)
from mpf_ros.core.errors import ConfigError, MapCompatibilityError
from mpf_ros.core import motion
from mpf_ros.core.hmm import (SpeedFilter, add_frame, local_contrast, max_outside_among,
                              window_mode)
from mpf_ros.core.methods.cnn import _standardise, _unit_rows
from mpf_ros.core.fusion import RULES

_log = logging.getLogger('mpf_ros')

#: Default sizes of the fast path (per frame): what measured within 0.01 of the exact path on
#: every development dataset (`python -m experiments.fast_check`).
CANDIDATES, SAMPLE, BEAM, COARSE_DIMS = 256, 512, 128, 64
#: Candidates while the velocity-state filter is unsure where the robot is (the previous
#: frame's confidence below WIDEN_BELOW, or no match yet): a lost robot is found again
#: through the coarse indices only, since its live states are elsewhere (``active_set``).
WIDE_CANDIDATES, WIDEN_BELOW = 1024, 0.5
#: Above this many HOG values (N x 6156) the fast path reads HOG from the memory-mapped 4-bit
#: codes instead of an int8 copy in memory (1 GB: about 170 000 templates).
HOG_INT8_BUDGET = 2 ** 30
#: Rows of int8 HOG turned into float32 at a time (about 3 MB: stays in cache).
BLOCK = 128
#: Hubs scored every frame (``FastEngine._note_hubs``), chosen anew every HUB_EVERY frames.
HUBS, HUB_EVERY = 64, 8
#: Templates per method kept in the set because they were the farthest from the last frame.
FAR = 4
#: Templates per method and end of the range taken from the coarse indices every frame: the
#: farthest of each (eq. 2 scales by the maximum over all N), and CNN-D's nearest and
#: farthest by its own index (its nearest is its own best template, which the range's
#: minimum and the fusion rule take; CNN-D has no candidates of its own).
EXTREMES = 16
# the sub-sample's stride of the threshold in ``_top``
TOP_STRIDE = 32
#: ``search='auto'`` uses the fast path from this many templates on (below it the exact path
#: is fast enough: 25 ms matching at N = 20 000 on the development VM).
AUTO_FROM = 30000
#: Cap on the pooled variance's worth as a template's prior (``FastEngine._prior_visits``):
#: templates whose variances are all alike would otherwise borrow without bound.
MAX_PRIOR_VISITS = 1e4


class _Rows:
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
        """The arrays the passes over the map computed (``state`` of a later ``_Rows``)."""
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
    _INT_MM: dict[int, bool] = {}

    def _int8_dot(self, rows, qf: np.ndarray) -> np.ndarray:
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
        known = _Rows._INT_MM.get(width)
        if known is not None:
            return known
        import time
        try:
            self._int_mm(rows, q8)
        except (RuntimeError, AttributeError):
            _Rows._INT_MM[width] = False
            return False
        best = {}
        for name, fn in (('mm', self._int_mm), ('blocks', self._float_blocks)):
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                fn(rows, q8)
                times.append(time.perf_counter() - t0)
            best[name] = min(times)
        _Rows._INT_MM[width] = best['mm'] < best['blocks']
        return _Rows._INT_MM[width]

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
                    cos = self._int8_dot(rows, q['hog']) * self._hog_scale[idx]
                out[m] = 1.0 - cos.astype(np.float64)
            elif m == 'cnn':
                # torch, not NumPy's BLAS: a second thread pool would slow the CNN forward
                rows = torch_from(self._cnn_codes[idx])
                cos = self._int8_dot(rows, q['cnn']) * self._cnn_scale[idx]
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

    def __init__(self, store, rows: _Rows, method: str, dims: int = COARSE_DIMS,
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
        import warnings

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
        return _top(self.scores(f), k)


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


class _SparseFilter:
    """``hmm.SpeedFilter`` over the active templates of each frame only (see module doc)."""

    def __init__(self, n: int, config: EngineConfig) -> None:
        proto = SpeedFilter(1, tuple(v * config.reference_speed for v in config.speed_classes),
                            config.v_max, config.speed_change_cost, config.speed_jitter_cost,
                            1.0 - 1.0 / config.s_max, config.eps, config.s_max,
                            config.speed_free_max * config.reference_speed,
                            config.speed_free_min * config.reference_speed,
                            config.free_speeds())
        self._proto = proto
        self.states, self.entries = proto.states, proto.entries
        self.state_speed = proto.state_speed
        self.stationary = proto.stationary
        self.moving = proto.moving
        self.moving_steps = proto.moving_steps
        self.mu = proto.change_cost
        self.memory = proto.memory
        self.log_eps = float(np.log(config.eps / max(n, 1)))
        self.history = config.s_max
        self.reset()

    def reset(self) -> None:
        self.t = -1
        self._idx: list = [None] * self.history
        self._scores: list = [None] * self.history
        self._jump = np.zeros((self.history, 2), np.int64)  # (state, template) of the best
        self._stay = np.zeros(self.history)  # each frame's stay cost (backtracking)

    def step(self, idx: np.ndarray, emission: np.ndarray, stop_cost: float = 0.0,
             weight: float = 1.0, move_cost: np.ndarray | None = None,
             stay_cost: float = 0.0) -> np.ndarray:
        self.t += 1
        h = self.history
        s = len(self.states)
        self._stay[self.t % h] = stay_cost
        if self.t == 0:
            cur = emission[None, :] - self._proto.start_cost[:, None]
        else:
            pidx, prev = self._idx[(self.t - 1) % h], self._scores[(self.t - 1) % h]
            kept = self._proto.entered(prev, stay_cost=stay_cost)
            cur = np.full((s, idx.shape[0]), -np.inf)
            lookup = {}
            for d in {d for e in self.entries for d, _ in e}:
                pos = np.searchsorted(pidx, idx - d)
                pos_c = np.minimum(pos, pidx.shape[0] - 1)
                lookup[d] = (pos_c, pidx[pos_c] == idx - d)
            for i, entries in enumerate(self.entries):
                row = cur[i]
                for d, cost in entries:
                    pos_c, ok = lookup[d]
                    np.maximum(row, np.where(ok, kept[i, pos_c], -np.inf) + cost, out=row)
            js, jk = self._jump[(self.t - 1) % h]
            jpos = int(np.searchsorted(pidx, jk))
            np.maximum(cur, prev[js, jpos] + self.log_eps, out=cur)
            add_frame(self, cur, emission, weight, stop_cost, move_cost)
        self._idx[self.t % h], self._scores[self.t % h] = idx, cur
        st, pos = divmod(int(np.argmax(cur)), idx.shape[0])
        self._jump[self.t % h] = (st, int(idx[pos]))
        return cur

    def backtrack(self, match_pos: int, length: int):
        h = self.history
        length = max(1, min(length, self.t + 1, h))
        path = np.empty(length, np.int64)
        state = np.empty(length, np.int64)
        idx, cur = self._idx[self.t % h], self._scores[self.t % h]
        path[-1], state[-1] = int(idx[match_pos]), int(np.argmax(cur[:, match_pos]))
        mu = self.mu
        for back in range(1, length):
            i = length - back
            pidx, prev = self._idx[(self.t - back) % h], self._scores[(self.t - back) % h]
            k, s = int(path[i]), int(state[i])
            best_v, best = -np.inf, None
            p = self.states[s][2]
            stay = self._stay[(self.t - back + 1) % h] if self.stationary[s] else 0.0
            for d, cost in self.entries[s]:
                j = k - d
                jp = int(np.searchsorted(pidx, j))
                if jp >= pidx.shape[0] or pidx[jp] != j:
                    continue
                col = np.where(self._proto.source_states[s], prev[:, jp], -np.inf)
                c2 = int(np.argmax(col))
                own = prev[p, jp] - stay
                v, src = (own, p) if own >= col[c2] - mu else (col[c2] - mu, c2)
                if v + cost > best_v:
                    best_v, best = v + cost, (j, src)
            js, jk = self._jump[(self.t - back) % h]
            jpos = int(np.searchsorted(pidx, jk))
            if best is None or prev[js, jpos] + self.log_eps > best_v:
                best = (int(jk), int(js))
            path[i - 1], state[i - 1] = best
        return path, np.array([self.state_speed[s] for s in state])


class SparseColumn:
    """A column over all N templates held sparsely: ``values`` at the sorted template indices
    ``idx``, and ``fill`` at every other template (``-inf`` when ``idx`` covers the map)."""

    __slots__ = ('idx', 'values', 'fill', 'n', '_seeds', '_ratios')

    def __init__(self, idx: np.ndarray, values: np.ndarray, fill: float, n: int) -> None:
        self.idx, self.values, self.n = idx, values, int(n)
        self.fill = float(fill) if idx.shape[0] < n else -np.inf
        self._seeds = None
        self._ratios: dict = {}  # ratio_at per (k, r): the window asks again every frame

    def seeds(self, log_eps: float) -> 'SparseColumn':
        """The templates whose emission can start a path above the jump level: within
        ``-log eps`` of the column's best (any other one, entered by the jump, stays below
        it). Used for the columns before the newest one in ``sparse_viterbi``."""
        if self._seeds is None:
            keep = self.values > self.values.max() + log_eps
            self._seeds = SparseColumn(self.idx[keep], self.values[keep], self.fill, self.n)
            self._seeds.fill = self.fill
        return self._seeds

    @property
    def n_fill(self) -> int:
        return self.n - self.idx.shape[0]

    def at(self, k: int) -> float:
        p = int(np.searchsorted(self.idx, k))
        if p < self.idx.shape[0] and self.idx[p] == k:
            return float(self.values[p])
        return self.fill

    def at_many(self, ks: np.ndarray) -> np.ndarray:
        """``at`` of every template in ``ks`` (one search for all of them)."""
        if not self.idx.shape[0]:
            return np.full(ks.shape, self.fill)
        p = np.minimum(np.searchsorted(self.idx, ks), self.idx.shape[0] - 1)
        return np.where(self.idx[p] == ks, self.values[p], self.fill)

    def argmax(self) -> int:
        p = int(np.argmax(self.values))
        if self.values[p] >= self.fill:
            return int(self.idx[p])
        listed = np.zeros(self.n, bool)  # a template outside idx is the best (rare)
        listed[self.idx] = True
        return int(np.argmin(listed))

    def max(self) -> float:
        return max(float(self.values.max()), self.fill)

    def max_outside(self, k: int, r: int) -> float:
        """``hmm.max_outside``: the largest value outside ``[k - r, k + r]``."""
        lo, hi = max(0, k - r), min(self.n, k + r + 1)
        a, b = np.searchsorted(self.idx, lo), np.searchsorted(self.idx, hi)
        out = -np.inf
        if a > 0:
            out = float(self.values[:a].max())
        if b < self.idx.shape[0]:
            out = max(out, float(self.values[b:].max()))
        fill_outside = self.n_fill - ((hi - lo) - (b - a))
        if fill_outside > 0:
            out = max(out, self.fill)
        return out

    def ratio_at(self, k: int, r: int) -> float:
        """``hmm.ratio_at`` (a column's values do not change: computed once per (k, r))."""
        key = (k, r)
        got = self._ratios.get(key)
        if got is None:
            outside = self.max_outside(k, r)
            got = 1.0 if not np.isfinite(outside) or outside == 0.0 else \
                float(self.at(k) / outside)
            self._ratios[key] = got
        return got


def sparse_viterbi(cols: list, v_max: int, eps: float, step_cost: np.ndarray | None = None):
    """``hmm.viterbi`` over sparse columns (oldest first): returns ``(path, score columns)``.

    A template outside a column's set has that column's ``fill`` emission. Scores are kept
    for the templates whose score is above the jump level ``best + log eps`` (the jump from
    the best template reaches every template at that level, so below it a template's own
    past does not count) and for the column's own set; every other template's score is one
    number per column, the background ``fill + jump level`` (the jump, or its background
    predecessor)."""
    log_eps = float(np.log(eps))
    n = cols[0].n
    sc = np.zeros(v_max + 1) if step_cost is None else np.asarray(step_cost, float)
    sc_best = float(sc.max())
    first = cols[0]
    scores = [SparseColumn(first.idx, first.values.copy(), first.fill, n)]
    jumps = []
    steps = np.arange(v_max + 1)
    for i in range(1, len(cols)):
        prev, col = scores[-1], cols[i]
        # only the newest column's every score is read afterwards; before it, a template
        # needs a score if it can be above the jump level: a seed or a live one's successor
        starts = col.seeds(log_eps).idx if i < len(cols) - 1 else col.idx
        g_pos = int(np.argmax(prev.values))
        best_prev = float(prev.values[g_pos])
        jump = best_prev + log_eps
        jumps.append((int(prev.idx[g_pos]), jump))
        pv = prev.values
        live = pv > jump
        a_idx, a_val = prev.idx[live], pv[live]
        # every live template's successors u = a + d with their candidate a's score + sc[d]
        succ = (a_idx[:, None] + steps[None, :]).ravel()
        cand = (a_val[:, None] + sc[None, :]).ravel()
        if succ.shape[0] and succ[-1] >= n:  # a_idx is sorted: only the map's end overflows
            inside = succ < n
            succ, cand = succ[inside], cand[inside]
        # the sorted union of the starts and the successors (np.unique's work, in fewer
        # steps: this loop runs S_max times a frame over a few templates each)
        u = np.concatenate((starts, succ))
        u.sort()
        if u.shape[0] > 1:
            first_of = np.empty(u.shape[0], bool)
            first_of[0] = True
            np.not_equal(u[1:], u[:-1], out=first_of[1:])
            u = u[first_of]
        pos = np.searchsorted(col.idx, u)
        pos_c = np.minimum(pos, max(col.idx.shape[0] - 1, 0))
        listed = col.idx[pos_c] == u if col.idx.shape[0] else np.zeros(u.shape, bool)
        e = np.where(listed, col.values[pos_c], col.fill)
        # each template's best in-window live predecessor and how many there are: the
        # successors scattered onto their place in u (every successor is in u)
        local = np.full(u.shape[0], -np.inf)
        if succ.shape[0]:
            at = np.searchsorted(u, succ)
            np.maximum.at(local, at, cand)
            found = np.bincount(at, minlength=u.shape[0])
        else:
            found = np.zeros(u.shape[0], np.int64)
        background = prev.fill if prev.n_fill > 0 else -np.inf
        # a predecessor in the window (min(u, v_max) + 1 of them exist) that is not live is
        # worth at most the jump: the jump below covers it
        np.maximum(local, min(background, jump) + sc_best, out=local,
                   where=found < np.minimum(u, v_max) + 1)
        values = e + np.maximum(local, jump)
        fill = col.fill + max(background + sc_best, jump)
        scores.append(SparseColumn(u, values, fill, n))
    # backtrack
    tau = len(cols)
    path = np.empty(tau, np.int64)
    path[-1] = scores[-1].argmax()
    back_d = steps[::-1]
    for i in range(tau - 1, 0, -1):
        k = int(path[i])
        prev = scores[i - 1]
        g, jump = jumps[i - 1]
        ds = back_d[v_max - min(v_max, k):]  # the smallest j = k - d first, as hmm.viterbi
        vals = prev.at_many(k - ds) + sc[ds]
        b = int(np.argmax(vals))  # the first maximum: the smallest j among ties
        best_v, best_j = float(vals[b]), k - int(ds[b])
        path[i - 1] = g if jump > best_v or (jump == best_v and g < best_j) else best_j
    return path, scores


class _SparseWindow:
    """``MPFEngine.push`` for the paper's window model over sparse emission columns."""

    def __init__(self, n: int, config: EngineConfig) -> None:
        self.n, self.config = n, config
        self._step_cost = None if config.step_penalty == 0 else \
            -config.step_penalty * np.abs(np.arange(config.v_max + 1) - config.reference_speed)
        self._hindsight = new_hindsight(config)
        self.reset()

    def reset(self) -> None:
        cfg = self.config
        self._cols: list = [None] * cfg.s_max
        self._keep = np.zeros((cfg.s_max, len(cfg.methods)))
        self._col_quality = np.ones(cfg.s_max)
        self._count = 0
        self._frame = -1
        self.evidence_seen = 0.0  # frames since the reset (the window model counts 1 each)
        self.final = None
        self.confidence_evidence = 1.0  # as MPFEngine.confidence_evidence
        self.previous = None  # the previous frame's match (accept_continuity)
        if self._hindsight is not None:
            self._hindsight.reset()

    def sequence_start(self, col_quality: np.ndarray) -> int:
        return MPFEngine.sequence_start(self, col_quality)

    def push(self, col: SparseColumn, keep: np.ndarray) -> MatchResult:
        cfg = self.config
        self._frame += 1
        slot = self._frame % cfg.s_max
        self._cols[slot] = col
        self._keep[slot] = keep
        self.evidence_seen += 1.0
        self._col_quality[slot] = col.ratio_at(col.argmax(), cfg.r_window)
        self._count = min(self._count + 1, cfg.s_max)
        if self._count < cfg.s_min:
            self.previous = None
            return MatchResult(frame=self._frame, status=NOT_LOCALIZED)
        order = [(self._frame - self._count + 1 + i) % cfg.s_max for i in range(self._count)]
        start = self.sequence_start(self._col_quality[order])
        em = [self._cols[o] for o in order[start:]]
        path, scores = sparse_viterbi(em, cfg.v_max, cfg.eps, self._step_cost)
        final = self.final = scores[-1]
        match = int(path[-1])
        speed = float(path[-1] - path[-2]) if len(path) > 1 else float('nan')
        if cfg.quality_measure == 'sequence':
            outside = final.max_outside(match, cfg.r_window)
            quality = 1.0 if not np.isfinite(outside) else \
                float(np.exp(-(final.at(match) - outside)))
        else:
            values = em if cfg.quality_source == 'emission' else scores
            quality = float(np.mean([values[i].ratio_at(int(path[i]), cfg.r_window)
                                     for i in range(len(path))]))
        quality, evidence = discounted(cfg, path, quality)
        conf_evidence, rate = hindsight_evidence(
            self._hindsight, self._frame, match, path, evidence,
            cfg.past_gate(self.evidence_seen))
        self.confidence_evidence = conf_evidence
        confidence = sparse_confidence(final, match, cfg.confidence_radius,
                                       cfg.confidence_temperature, conf_evidence)
        previous, self.previous = self.previous, match
        return localized_result(cfg, self._frame, match, quality, confidence, path,
                                self._keep[order[start:]], speed, self.evidence_seen, previous,
                                revision_rate=rate)


def sparse_confidence(final: SparseColumn, match: int, r: int, temperature: float,
                      evidence: float) -> float:
    """``hmm.posterior_confidence`` over a sparse score column."""
    top = final.at(match)
    scale = evidence / temperature
    z = np.exp((final.values - top) * scale)
    zf = float(np.exp((final.fill - top) * scale)) if final.n_fill > 0 else 0.0
    lo, hi = max(0, match - r), min(final.n, match + r + 1)
    a, b = np.searchsorted(final.idx, lo), np.searchsorted(final.idx, hi)
    near = float(z[a:b].sum()) + zf * ((hi - lo) - (b - a))
    total = float(z.sum()) + zf * final.n_fill
    if not np.isfinite(total) or total <= 0.0:
        return 0.0
    return float(min(1.0, near / total))


class FastEngine:
    """Per-frame matching over an active set of templates (module doc). ``step(desc)`` takes
    a frame's descriptors (``extractor.extract`` output) and returns a ``MatchResult`` like
    ``MPFEngine.step`` does with the exact distances."""

    def __init__(self, store, config: EngineConfig, candidates: int = CANDIDATES,
                 sample: int = SAMPLE, beam: int = BEAM, coarse_dims: int = COARSE_DIMS,
                 seed: int = 0, control_variate: bool = True,
                 wide_candidates: int = WIDE_CANDIDATES,
                 cache_dir: str | Path | None = None, one_product: bool = True) -> None:
        """``cache_dir``: a folder for the index this engine derives from the map
        (``core/fast_cache.py``): loaded from there when an entry for this map and these sizes
        exists, else built and written there; ``None``: built, not cached.
        ``cache_status`` says what happened. ``one_product``: rank with every coarse index
        in one int8 product a frame (``Ranking``); False: one product per index, as before
        2026-12-21 (kept for ``scripts/bench_ranking.py``)."""
        for name, v in (('candidates', candidates), ('sample', sample), ('beam', beam),
                        ('coarse_dims', coarse_dims), ('wide_candidates', wide_candidates)):
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f'fast path {name}: expected an integer >= 1, got {v!r}')
        for name, v in (('control_variate', control_variate), ('one_product', one_product)):
            if not isinstance(v, (bool, np.bool_)):
                raise ConfigError(f'fast path {name}: expected true or false, got {v!r}')
        self.control_variate = bool(control_variate)
        if config.contrast_window:
            raise ConfigError('the fast path does not support contrast_window (it needs every '
                              "template's neighbours); use search='exact'")
        if config.motion_model == 'speed' and config.quality_measure != 'sequence':
            raise ConfigError("the fast path with motion_model 'speed' scores the quality as "
                              "'sequence' (quality_measure); use search='exact'")
        self.config = config
        self.methods = config.methods
        # the ends of the ranges (``EXTREMES``) where the observation scales by max D over all
        # N (eq. 2, ``normalisation='minmax'``, both presets); ``normalisation='robust'``
        # takes its scale from the sample's quantile and needs no maximum
        self.range_ends = config.normalisation == 'minmax'
        n = self.n = store.n_templates
        self.candidates, self.beam = int(candidates), int(beam)
        # the window model (paper preset) has no calibrated confidence to widen on
        self.wide_candidates = max(self.candidates, int(wide_candidates)) \
            if config.motion_model == 'speed' else self.candidates
        t0 = time.perf_counter()
        state, key = self._cached_state(store, cache_dir, coarse_dims)
        self.rows = _Rows(store, self.methods, state=_part(state, 'rows.'))
        # one coarse index per descriptor the methods use (CNN-D shares the CNN's): each
        # method's own nearest templates are in the set, as its own best template is what
        # the fusion rule and the observation's range are taken from
        # (CNN-D alone has none: its candidates are the sample and the live states)
        kinds = [m for m in ('cnn', 'hog', 'sad') if m in self.methods]
        build = key is not None and state is None  # fitted here and cached afterwards

        def index(m: str) -> CoarseIndex:
            part = _part(state, f'coarse.{m}.')
            if part is not None and not {'mean', 'axes', 'codes', 'scale'} <= set(part):
                part = None  # an incomplete cached part: fitted again
            return CoarseIndex(store, self.rows, m, coarse_dims, state=part, keep_state=build)
        self.coarse = [index(m) for m in kinds]
        # CNN-D's index ranks the ends of its range only (``active_set``)
        self.cnnd_index = index('cnnd') if 'cnnd' in self.methods and self.range_ends \
            else None
        took = time.perf_counter() - t0
        if key is not None and state is None:
            arrays = {f'rows.{k}': v for k, v in self.rows.export().items()}
            for c in self.coarse + ([self.cnnd_index] if self.cnnd_index else []):
                arrays.update({f'coarse.{c.method}.{k}': v for k, v in c.export().items()})
            from mpf_ros.core import fast_cache
            ok, why = fast_cache.save(cache_dir, key, arrays)
            self.cache_status += (f'built in {took:.1f} s and cached in {cache_dir}/{key} '
                                  f'({fast_cache.entry_bytes(cache_dir, key) / 1e6:.0f} MB)'
                                  if ok else f'built in {took:.1f} s, not cached ({why})')
        elif state is not None:
            self.cache_status = f'loaded from {cache_dir}/{key} in {took:.1f} s'
        else:
            self.cache_status += f'built in {took:.1f} s'
        _log.info('fast path index: %s', self.cache_status)
        # every coarse index ranked in one product a frame (CNN-D's last)
        ranked = self.coarse + ([self.cnnd_index] if self.cnnd_index else [])
        self._ranking = Ranking(ranked, bool(one_product)) if ranked else None
        self._table = None  # the rankings' (k + 1, N) buffer (active_set)
        for m in store.descriptors:  # the passes above read the whole map once
            store.stored(m).release()
        rng = np.random.default_rng(seed)
        self._perm = rng.permutation(n)
        self._sample_size = min(n, int(sample))
        self.sample = np.sort(self._perm[:self._sample_size])
        m = len(self.methods)
        self._view = motion.for_store(store, config)
        self._window = None
        if config.motion_model == 'speed':
            self._filter = _SparseFilter(n, config)
        else:
            self._filter = None
            self._window = _SparseWindow(n, config)
        self._keep = np.zeros((config.s_max, m))
        self._weights = np.ones(config.s_max)  # frames of evidence of each buffered frame
        self._hindsight = new_hindsight(config) if self._filter is not None else None
        self._ts = config.template_standardise
        if self._ts:
            # per method and template: over the frames it was sampled in, the sums of
            # d - mu_f, d and d^2, and their count (see _standardise)
            self._sums = np.zeros((4, m, n))
        self.reset()
        self.last_active = 0

    def reset(self) -> None:
        self._frame = -1
        self._count = 0
        self._evidence_seen = 0.0  # frames of evidence since the reset (accept_min_evidence)
        self.confidence_evidence = 1.0  # as MPFEngine.confidence_evidence
        self._previous = None  # the previous frame's match (accept_continuity)
        if self._hindsight is not None:
            self._hindsight.reset()
        self.rows.reset()
        self._tracked = np.empty(0, np.int64)
        self._far = np.empty(0, np.int64)
        self._hubs = np.empty(0, np.int64)
        self._coarse_now = {}
        self._last_confidence = 0.0
        self._hub_sum = np.zeros(self.n)
        self._hub_count = np.zeros(self.n)
        if self._filter is not None:
            self._filter.reset()
        if self._window is not None:
            self._window.reset()
        if self._view is not None:
            self._view.reset()
        if self._ts:
            self._sums[:] = 0.0
            self._t1 = np.zeros(len(self.methods))
            self._t3 = np.zeros(len(self.methods))
            # per method: the visits' sum of squared deviations from their template's mean
            # over the visits, and its degrees of freedom, summed over all templates
            self._pool = np.zeros((len(self.methods), 2))
            self._tau = np.zeros((len(self.methods), 2))
            # per method: sums over all frames of each template's coarse similarity, and over
            # its visits of that minus the frame's mean (rows 0, 1); the sums of the frame
            # means and of the regression's cross products (``_standardise``)
            self._cv = np.zeros((len(self.methods), 2, self.n))
            self._cvt = np.zeros((len(self.methods), 3))

    def _cached_state(self, store, cache_dir, coarse_dims: int):
        """``(arrays of a cache entry or None, the entry's key or None)``."""
        self.cache_status = ''
        if cache_dir is None:
            return None, None
        from mpf_ros.core import fast_cache
        key = fast_cache.cache_key(store, self.methods, coarse_dims,
                                   {'hog_int8_budget': HOG_INT8_BUDGET,
                                    'range_ends': self.range_ends})
        if key is None:
            self.cache_status = 'not cached (a map built in memory, not loaded from a file); '
            return None, None
        state, why = fast_cache.load(cache_dir, key)
        if state is None and why != 'no entry':
            self.cache_status = f'cache entry {key} ignored ({why}); '
        return state, key

    @property
    def frames_seen(self) -> int:
        return self._frame + 1

    @property
    def evidence_seen(self) -> float:
        """Frames of evidence since the reset (``MPFEngine.evidence_seen``)."""
        return self._window.evidence_seen if self._window is not None else self._evidence_seen

    @property
    def config(self) -> EngineConfig:
        return self._config

    @config.setter
    def config(self, value: EngineConfig) -> None:
        # the node changes the acceptance at run time: the sparse window model reads it too
        self._config = value
        if getattr(self, '_window', None) is not None:
            self._window.config = value

    # -- which templates -------------------------------------------------------------------
    def active_set(self, q, desc) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(active templates sorted, mask of the sampled ones, mask of those that are only
        in the sample)``."""
        # each method's own nearest templates, and the nearest by all of them together (the
        # sum of the methods' standardised similarities: what the fused emission rewards)
        # more of them while the filter is unsure (WIDE_CANDIDATES)
        wanted = self.candidates if self._last_confidence >= WIDEN_BELOW else \
            self.wide_candidates
        per = max(1, wanted // (len(self.coarse) + 1))
        everything = [] if self._ranking is None else self._ranking.scores(
            [c.query_feature(q, desc) for c in self._ranking.indices])
        scores = everything[:len(self.coarse)]
        # kept for template standardisation: a template's coarse similarity is known every
        # frame, its exact distance only in the frames it is scored in (``_standardise``)
        self._coarse_now = {c.method: x for c, x in zip(self.coarse, scores)}
        scores = [x for x in scores if x is not None]
        # the ends of each method's range over all N (eq. 2's maximum, and CNN-D's minimum):
        # the templates the coarse indices put farthest from this frame, and CNN-D's nearest
        # and farthest by its own index
        ends = []
        if self.cnnd_index is not None:
            x = everything[-1]
            ends += [_top(x, EXTREMES), _top(x, EXTREMES, largest=False)]
        top = np.empty(0, np.int64)
        if scores:
            import torch
            k = len(scores)
            rows = k + 1 if k > 1 else k
            if self._table is None or self._table.shape[0] != rows:
                self._table = torch.empty((rows, self.n), dtype=scores[0].dtype)
            table = self._table  # (k [+ 1], N), reused: no (k, N) temporaries a frame
            for r, x in enumerate(scores):
                table[r].copy_(x)
            if k > 1:
                # sum of the standardised similarities; the offsets do not change the
                # ranking, and each scale comes from the sample's templates (row by row in
                # place: a reduction over the first axis of (k, N) was 1 ms a frame)
                at = table[:k].index_select(1, torch_from(self.sample))
                w = 1.0 / (at.std(dim=1) + 1e-12)
                torch.mul(table[0], w[0], out=table[k])
                for r in range(1, k):
                    table[k].add_(table[r] * w[r])
            top = _top_rows(table, per) if per < table.shape[1] else np.arange(table.shape[1])
            if EXTREMES > 0 and self.range_ends:  # each index's farthest
                ends.append(np.arange(self.n) if EXTREMES >= self.n else
                            _top_rows(table[:k], EXTREMES, largest=False))
        # the sample walks through a fixed random order of the map, a new block every frame:
        # an unbiased sample each frame, and every template visited every N / sample frames
        s, n = self._sample_size, self.n
        start = ((self._frame + 1) * s) % n
        block = self._perm[start:start + s]
        if block.shape[0] < s:
            block = np.concatenate([block, self._perm[:s - block.shape[0]]])
        self.sample = np.sort(block)
        others = np.concatenate([top, self._tracked, self._far, self._hubs] + ends)
        idx = np.unique(np.concatenate([self.sample, others]))
        in_sample = _members(idx, self.sample)
        pure = in_sample & ~_members(idx, others)
        return idx, in_sample, pure

    # -- observation -----------------------------------------------------------------------
    def _standardise(self, i: int, d: np.ndarray, idx: np.ndarray, in_sample: np.ndarray,
                     steady: np.ndarray):
        """Template standardisation (``MPFEngine._standardise_templates``) from the frames a
        template was in the *sample* (not the frames it was a candidate in: those are the
        frames where it looked like the query, a biased view of its statistics).

        With ``mu_f`` the frame's mean distance over the map (estimated from the sample), a
        template's mean over all frames is ``E_all[mu] + E_vis[d - mu]``, ``E_vis`` over the
        frames it was sampled in; a template not sampled yet takes the frame's mean (its
        residual is 0). Its variance over the frames is its visits' own variance, shrunk
        towards the pooled variance of all templates' visits by a prior whose worth in
        visits is estimated from how much the templates' variances differ
        (``_template_variance``, ``_prior_visits``; no shrinking when every template is
        sampled every frame: then both are the exact ones). Not ``E_all[mu^2] +
        E_vis[d^2 - mu^2] - mean^2``: that holds the frame means' variance over all frames
        against the template's covariance with them over its few visits, which cancel for
        a template whose distances do not follow the frame mean, and the visits' noise in
        the covariance then came out as 2-6x the exact variance for HOG (and 1.1-1.9x for
        SAD, CNN-D) on Nordland, inflating the closest templates' z-scores towards 0. The
        exact path's prior, worth ``template_prior`` frames of the current frame's
        statistics, follows.

        With a coarse index for the method (``control_variate``), the mean uses the coarse
        similarity ``c`` of every template in every frame: with ``u = c - (the frame's mean
        c over all N)`` and ``beta`` the slope of ``d - mu_f`` on ``u`` over the sample (pooled
        over the frames), ``E_all[d - mu] = beta E_all[u] + E_vis[d - mu - beta u]``, the first
        term exact, the second shrunk by the prior as before. Exact again when every template
        is sampled every frame. The variance has no control variate (one on ``c^2`` was
        measured and made the fast path worse)."""
        t = self._frame + 1
        ds = d[in_sample]
        mu, var = float(ds.mean()), float(ds.var())
        self._t1[i] += mu
        self._t3[i] += var
        s = self._sums[:, i]
        vis, dv = idx[steady], d[steady]
        before = _squared_deviations(s[:, vis])
        first = s[2, vis] == 0.0
        s[0, vis] += dv - mu
        s[1, vis] += dv
        s[2, vis] += 1.0
        s[3, vis] += dv * dv
        self._pool[i, 0] += float((_squared_deviations(s[:, vis]) - before).sum())
        self._pool[i, 1] += float(vis.shape[0] - np.count_nonzero(first))
        n_vis = s[2, idx]
        seen = n_vis > 0
        # a template's own visits are few (one frame in N / sample): shrink its residuals
        # towards the map's (0 and the frame variance) by the exact path's prior, worth
        # template_prior frames, counted in visits (rho = sample / N of a frame); no
        # shrinking when every template is sampled every frame (rho = 1: exact)
        rho = self._sample_size / self.n
        c = self.config.template_prior * rho * (1.0 - rho)
        safe = np.where(seen, n_vis, 1.0) + c
        mean = self._t1[i] / t + np.where(seen, s[0, idx] / safe, 0.0)
        coarse = self._coarse_now.get(self.methods[i]) if self.control_variate else None
        if coarse is not None:
            # control variate (the mean only): the coarse similarity c of every template is
            # known every frame, so E_all[u] (u = c minus the frame's mean c) is exact; the
            # residual d - mu = beta u + e, with beta the slope of d on c over the sample
            # (pooled over the frames), leaves only E_all[e] to estimate from the visits
            cs = coarse.numpy()  # float32 (N,): read in place, no float64 copy of all N
            cmu = float(cs.mean(dtype=np.float64))
            cv, ct = self._cv[i], self._cvt[i]
            cv[0] += cs
            ct[0] += cmu
            cv[1, vis] += cs[vis].astype(np.float64) - cmu
            x = cs[idx[in_sample]].astype(np.float64) - cmu
            x -= x.mean()
            ct[1] += float(x @ (ds - mu))
            ct[2] += float(x @ x)
            beta = ct[1] / ct[2] if ct[2] > 0 else 0.0
            u_all = (cv[0, idx] - ct[0]) / t
            mean_c = self._t1[i] / t + beta * u_all + np.where(
                seen, (s[0, idx] - beta * cv[1, idx]) / safe, 0.0)
        else:
            mean_c = mean
        self._note_spread(i, idx[in_sample])
        m2 = t * self._template_variance(i, idx)
        w0 = self.config.template_prior
        mean_eff = (t * mean_c + w0 * mu) / (t + w0)
        var_eff = (m2 + w0 * var) / (t + w0)
        std = np.sqrt(var_eff)
        return np.where(std > 1e-12, (d - mean_eff) / np.where(std > 1e-12, std, 1.0), 0.0)

    def _template_variance(self, i: int, idx: np.ndarray) -> np.ndarray:
        """Each template's variance over the frames (method ``i``, templates ``idx``): its
        visits' own, with a prior worth ``_prior_visits`` visits (times ``1 - sample / N``:
        none when every template is sampled every frame, exact) of the pooled variance of
        all templates' visits (before any template has two visits: the frames' variance
        over the map)."""
        s = self._sums[:, i]
        n_vis = s[2, idx]
        pool, df = self._pool[i]
        pooled = pool / df if df > 0 else self._t3[i] / (self._frame + 1)
        w = self._prior_visits(i) * (1.0 - self._sample_size / self.n)
        weight = n_vis + w
        return np.where(weight > 0, (_squared_deviations(s[:, idx]) + w * pooled)
                        / np.where(weight > 0, weight, 1.0), pooled)

    def _prior_visits(self, i: int) -> float:
        """The worth, in visits, of the pooled variance as a prior for one template's
        (empirical Bayes, as for moderated variances): ``2 / tau^2``, with ``tau^2`` the
        spread of the log variances across templates beyond what their visits' sampling
        noise explains (``_note_spread``). Templates whose variances are alike borrow much
        from the pool, templates that differ little; ``template_prior`` until the spread is
        known."""
        total, frames = self._tau[i]
        if frames < 1:
            return self.config.template_prior
        return float(min(MAX_PRIOR_VISITS, 2.0 / max(total / frames, 2.0 / MAX_PRIOR_VISITS)))

    def _note_spread(self, i: int, sample: np.ndarray) -> None:
        """Add this frame's estimate of ``tau^2`` for method ``i`` (``_prior_visits``) from
        the sampled templates with at least 3 visits: the variance of their log visit
        variances minus the mean sampling variance of a log chi-square variance with
        ``n - 1`` degrees of freedom (``trigamma((n - 1) / 2)``). Needs 10 such templates."""
        s = self._sums[:, i][:, sample]
        s = s[:, s[2] >= 3]
        ss = _squared_deviations(s)
        keep = ss > 0
        if np.count_nonzero(keep) < 10:
            return
        df = s[2, keep] - 1.0
        x = 0.5 * df  # trigamma(x) ~ 1/x + 1/(2 x^2) + 1/(6 x^3), within 1.5 % from x = 1
        trigamma = 1.0 / x + 0.5 / x ** 2 + 1.0 / (6.0 * x ** 3)
        spread = float(np.log(ss[keep] / df).var() - trigamma.mean())
        self._tau[i, 0] += max(spread, 0.0)
        self._tau[i, 1] += 1.0

    def _normalise(self, d: np.ndarray, in_sample: np.ndarray) -> np.ndarray:
        """Eq. 2 (or the robust quantile form) with the range over all N estimated: the
        minimum over the active set (it holds the closest templates), the maximum (or the
        quantile) over the active set and the sample."""
        cfg = self.config
        eps = cfg.eps
        if not np.all(np.isfinite(d)):
            return np.full(d.shape, 1.0 - eps)
        lo = float(d.min())
        if cfg.normalisation == 'robust':
            ds = d[in_sample]
            hi = float(np.quantile(ds, cfg.robust_quantile)) if ds.size else float(d.max())
        else:
            hi = float(d.max())
        if hi <= lo:
            return np.full(d.shape, 1.0 - eps)
        o = np.minimum((hi - d) / (hi - lo), 1.0) - eps
        o[o < cfg.o_thresh] = eps
        return np.maximum(o, eps)

    def _fuse(self, obs: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """The fusion rule of ``core/fusion.py`` with template indices (not positions in the
        active set) as the rules' "best index"."""
        return RULES[self.config.fusion](obs, self.methods, self.config.r_window, index=idx)

    # -- one frame -------------------------------------------------------------------------
    def step(self, desc) -> MatchResult:
        cfg = self.config
        view_change = self._view.update(desc['sad']) if self._view is not None else None
        q = self.rows.prepare(desc)
        idx, in_sample, pure = self.active_set(q, desc)
        self.last_active = int(idx.shape[0])
        self._frame += 1
        dist = self.rows.distances(q, idx)
        # templates scored for reasons that do not depend on this frame (the sample, the
        # hubs chosen before it): their distances are fair samples of their statistics
        steady = in_sample | _members(idx, self._hubs)
        obs = np.empty((len(self.methods), idx.shape[0]))
        far = []
        closeness = np.zeros(int(in_sample.sum()))
        for i, m in enumerate(self.methods):
            d = np.asarray(dist[m], np.float64)
            ds = d[in_sample]
            closeness += (ds.mean() - ds) / (ds.std() + 1e-12)
            if self._ts:
                d = self._standardise(i, d, idx, in_sample, steady)
            obs[i] = self._normalise(d, in_sample)
            x = min(FAR, d.shape[0])
            far.append(idx[np.argpartition(-d, x - 1)[:x]])
        # the templates farthest from this frame stay in the next frame's set: eq. 2 scales
        # by max(D) over all N, and the farthest templates (blank frames, other scenes) are
        # the same from one frame to the next, so the range is taken over the same extremes
        self._far = np.unique(np.concatenate(far))
        keep = self._fuse(obs, idx)
        if keep.dtype == bool:
            emission = np.log(obs[keep]).sum(axis=0)
            floor = float(keep.sum()) * math.log(cfg.eps)
        else:
            emission = keep @ np.log(obs)
            floor = float(keep.sum()) * math.log(cfg.eps)
        self._note_hubs(idx[in_sample], closeness)
        if self._window is not None:
            # a template outside the active set: a typical template of this frame (the
            # median emission of the sample's templates outside the candidates and beam)
            typical = emission[pure] if pure.any() else emission[in_sample]
            col = SparseColumn(idx, emission, float(np.median(typical)) if typical.size
                               else floor, self.n)
            result = self._window.push(col, keep)
            self.confidence_evidence = self._window.confidence_evidence
            self._track_from(self._window.final if result.localized else col)
            return result
        slot = self._frame % cfg.s_max
        self._keep[slot] = keep
        weight = motion.evidence_weight(view_change) if cfg.view_evidence else 1.0
        self._evidence_seen += weight
        self._weights[slot] = weight
        cur = self._filter.step(
            idx, emission, motion.stop_cost(cfg.stop_view_cost, view_change), weight,
            None if self._view is None else motion.move_cost(
                cfg.move_view_cost, view_change, self._view.map_steps, idx,
                self._view.ceiling),
            0.0 if self._view is None else motion.stop_cost(cfg.stay_view_cost,
                                                            self._view.change2))
        self._count = min(self._count + 1, cfg.s_max)
        final = cur.max(axis=0)
        self._track(idx, final)
        if self._count < cfg.s_min:
            self._previous = None
            return MatchResult(frame=self._frame, status=NOT_LOCALIZED)
        pos = int(np.argmax(final))
        path, speeds = self._filter.backtrack(pos, self._count)
        order = [(self._frame - self._count + 1 + i) % cfg.s_max for i in range(self._count)]
        if cfg.match_by_window(float(speeds[-1]), view_change):
            _, evidence = discounted(cfg, path, 1.0, self._weights[order], float(speeds[-1]))
            best = self._window_mode(final, idx, pure, evidence)
            if best != pos:
                pos = best
                path, speeds = self._filter.backtrack(pos, self._count)
        match = int(idx[pos])
        outside = max_outside_among(final, idx, match, cfg.r_window)
        quality = 1.0 if not np.isfinite(outside) else float(np.exp(-(final[pos] - outside)))
        quality, evidence = discounted(cfg, path, quality, self._weights[order],
                                       float(speeds[-1]))
        conf_evidence, rate = hindsight_evidence(
            self._hindsight, self._frame, match, path, evidence,
            cfg.past_gate(self._evidence_seen))
        self.confidence_evidence = conf_evidence
        confidence = self._last_confidence = self._confidence(final, idx, pure, pos,
                                                              conf_evidence)
        previous, self._previous = self._previous, match
        return localized_result(cfg, self._frame, match, quality, confidence, path,
                                self._keep[order], speeds[-1], self._evidence_seen, previous,
                                revision_rate=rate)

    def _rest_weight(self, z_pure: np.ndarray, n_active: int) -> float:
        """The posterior weight of each template outside the active set (of ``n_active``):
        the mean of the sample's templates outside the candidates and beam, ``z_pure`` (0
        when every template is active)."""
        if self.n > n_active and z_pure.size:
            return float(z_pure.mean())
        return 0.0

    def _window_mode(self, final, idx, pure, evidence) -> int:
        """``hmm.window_mode`` over all N, among the active templates (sorted ``idx``): the
        position in ``idx`` of the template whose +-R window holds the most mass, the
        templates outside the active set at ``_rest_weight`` each."""
        cfg = self.config
        scale = evidence / cfg.confidence_temperature
        rest = self._rest_weight(np.exp((final[pure] - final.max()) * scale), idx.shape[0])
        return window_mode(final, cfg.confidence_radius, cfg.confidence_temperature,
                           evidence, idx, self.n, rest)

    def _confidence(self, final, idx, pure, pos, evidence) -> float:
        """``hmm.posterior_confidence`` over all N: the active templates exactly, the
        others as the sample's templates outside the candidates and beam stand for them."""
        cfg = self.config
        z = np.exp((final - final[pos]) * (evidence / cfg.confidence_temperature))
        match = int(idx[pos])
        r = cfg.confidence_radius
        near = (idx >= match - r) & (idx <= match + r)
        rest = self._rest_weight(z[pure], idx.shape[0])
        total = float(z.sum()) + (self.n - idx.shape[0]) * rest
        if not np.isfinite(total) or total <= 0.0:
            return 0.0
        return float(min(1.0, z[near].sum() / total))

    def _note_hubs(self, idx: np.ndarray, closeness: np.ndarray) -> None:
        """Hubs: templates that are closer than the map's average to every query (a generic
        view, a blank frame), scored by ``closeness``, the sum over the methods of
        ``(mean - d) / std`` of this frame's sampled distances, from the sample's visits
        only (a candidate is scored because it looked close, which says nothing about the
        other frames). No single frame puts a hub among a method's nearest, but over a
        sequence its steady, fair emission can add up to the best path (the exact path
        lets it win; template standardisation in the robust preset, which needs its
        statistics, makes it ordinary). The ``HUBS`` with the highest mean closeness
        (shrunk by a prior of 4 visits at 0) are scored every frame; they are chosen anew
        every ``HUB_EVERY`` frames (an O(N) pass)."""
        self._hub_sum[idx] += closeness
        self._hub_count[idx] += 1.0
        if self._frame % HUB_EVERY == 0:
            excess = self._hub_sum / (self._hub_count + 4.0)
            h = min(HUBS, self.n)
            top = np.argpartition(-excess, h - 1)[:h] if h < self.n else np.arange(self.n)
            self._hubs = top[excess[top] > 0].astype(np.int64)

    def _track(self, idx: np.ndarray, final: np.ndarray) -> None:
        """Keep the templates whose score is above what the jump from the best state gives
        every template (``best + log eps/N``): below it a state's own past no longer
        counts (the filter takes the jump instead), so dropping it loses nothing. At most
        ``beam`` of them, the best."""
        alive = np.flatnonzero(final > final.max() + self._filter.log_eps)
        if alive.shape[0] > self.beam:
            alive = alive[np.argpartition(-final[alive], self.beam - 1)[:self.beam]]
        self._successors(idx[alive])

    def _track_from(self, final: SparseColumn) -> None:
        """The window model's version of ``_track`` (its jump costs ``log eps``)."""
        v = final.values
        alive = np.flatnonzero(v > final.max() + math.log(self.config.eps))
        if alive.shape[0] > self.beam:
            alive = alive[np.argpartition(-v[alive], self.beam - 1)[:self.beam]]
        self._successors(final.idx[alive])

    def _successors(self, best: np.ndarray) -> None:
        steps = np.arange(-1, self.config.v_max + 1)
        nxt = (best[:, None] + steps[None, :]).ravel()
        self._tracked = np.unique(nxt[(nxt >= 0) & (nxt < self.n)])


def _squared_deviations(s: np.ndarray) -> np.ndarray:
    """Sum of squared deviations from their mean of each template's visits, from its rows
    of ``FastEngine._sums`` (sum, count, sum of squares in rows 1-3); 0 without visits."""
    return np.maximum(s[3] - s[1] * s[1] / np.maximum(s[2], 1.0), 0.0)


def _part(state: dict | None, prefix: str) -> dict | None:
    """The arrays of ``state`` under ``prefix`` (prefix removed), ``None`` without state."""
    if state is None:
        return None
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def _members(idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``np.isin(idx, values)`` for a sorted, duplicate-free ``idx``: one binary search per
    value instead of a sort of both (the active set is rebuilt every frame)."""
    mask = np.zeros(idx.shape[0], bool)
    if idx.shape[0] and values.shape[0]:
        pos = np.minimum(np.searchsorted(idx, values), idx.shape[0] - 1)
        mask[pos[idx[pos] == values]] = True
    return mask


def _top(scores, k: int, largest: bool = True) -> np.ndarray:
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


def _top_rows(table, k: int, largest: bool = True) -> np.ndarray:
    """``_top`` of every row of a 2-D table, concatenated."""
    return np.concatenate([_top(table[r], k, largest) for r in range(table.shape[0])])


def torch_from(a: np.ndarray):
    import torch
    return torch.from_numpy(np.ascontiguousarray(a))


def resolve_search(search: str, n_templates: int, config: EngineConfig) -> str:
    """``'exact'``, ``'fast'``, or ``'auto'``: fast from ``AUTO_FROM`` templates on."""
    if search not in ('exact', 'fast', 'auto'):
        raise ConfigError(f"search: expected 'exact', 'fast' or 'auto', got {search!r}")
    if search == 'auto':
        return 'fast' if n_templates >= AUTO_FROM and not config.contrast_window else 'exact'
    return search

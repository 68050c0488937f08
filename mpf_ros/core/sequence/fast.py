"""The fast path for large maps: exact scores over a small set of templates per frame.

Per frame: (1) an active set of templates, the union of the coarse indices' candidates
(``core/map/fast_index.py``), the successors of the sequence model's live states, a random
sample of the map (the statistics over all N are estimated from it) and the ends of each
method's range; (2) exact distances to the active templates only; (3) the exact path's
observation, fusion and sequence model over them (``core/sequence/sparse.py``), the
templates outside the set standing in at what the exact path would give them. Template
standardisation takes each template's statistics from the frames it was sampled in, not the
frames it was a candidate in (``FastEngine.standardise``). docs/algorithm.md (the map) has
the whole method, when it is used and what it costs in accuracy.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np

from mpf_ros.core.config import EngineConfig
from mpf_ros.core.errors import ConfigError
from mpf_ros.core.map.fast_index import (COARSE_DIMS, HOG_INT8_BUDGET, CoarseIndex, Ranking,
                                         Rows, members, state_part, top_k, top_rows,
                                         torch_from)
from mpf_ros.core.sequence import motion
from mpf_ros.core.decide.confidence import (discounted, hindsight_evidence, new_hindsight,
                                          rest_weight, sparse_posterior_confidence,
                                          sparse_window_mode)
from mpf_ros.core.decide.posterior import Belief
from mpf_ros.core.sequence.engine import NOT_LOCALIZED, MatchResult, localized_result
from mpf_ros.core.sequence.fusion import RULES
from mpf_ros.core.sequence.hmm import max_outside_among
from mpf_ros.core.sequence.offroute import frame_evidence, off_probability
from mpf_ros.core.sequence.sparse import SparseColumn, SparseFilter, SparseWindow

_log = logging.getLogger('mpf_ros')

#: Default sizes of the fast path (per frame): what measured within 0.01 of the exact path on
#: every development dataset (`python -m experiments.fast_check`).
CANDIDATES, SAMPLE, BEAM = 256, 512, 128
#: Candidates while the velocity-state filter is unsure where the robot is (the previous
#: frame's confidence below WIDEN_BELOW, or no match yet): a lost robot is found again
#: through the coarse indices only, since its live states are elsewhere (``active_set``).
WIDE_CANDIDATES, WIDEN_BELOW = 1024, 0.5
#: Hubs scored every frame (``FastEngine._note_hubs``), chosen anew every HUB_EVERY frames.
HUBS, HUB_EVERY = 64, 8
#: Templates per method kept in the set because they were the farthest from the last frame.
FAR = 4
#: Templates per method and end of the range taken from the coarse indices every frame: the
#: farthest of each (eq. 2 scales by the maximum over all N), and CNN-D's nearest and
#: farthest by its own index (its nearest is its own best template, which the range's
#: minimum and the fusion rule take; CNN-D has no candidates of its own).
EXTREMES = 16
#: ``search='auto'`` uses the fast path from this many templates on (below it the exact path
#: is fast enough: 25 ms matching at N = 20 000 on the development VM).
AUTO_FROM = 30000
#: Cap on the pooled variance's worth as a template's prior (``FastEngine.prior_visits``):
#: templates whose variances are all alike would otherwise borrow without bound.
MAX_PRIOR_VISITS = 1e4


class FastEngine:
    """Per-frame matching over an active set of templates (module doc). ``step(desc)`` takes
    a frame's descriptors (``extractor.extract`` output) and returns a ``MatchResult`` like
    ``MPFEngine.step`` does with the exact distances."""

    def __init__(self, store, config: EngineConfig, candidates: int = CANDIDATES,
                 sample: int = SAMPLE, beam: int = BEAM, coarse_dims: int = COARSE_DIMS,
                 seed: int = 0, control_variate: bool = True,
                 wide_candidates: int = WIDE_CANDIDATES,
                 cache_dir: str | Path | None = None, one_product: bool = True,
                 segments=None) -> None:
        """``cache_dir``: a folder for the index this engine derives from the map
        (``core/map/fast_cache.py``): loaded from there when an entry for this map and these
        sizes exists, else built and written there; ``None``: built, not cached.
        ``cache_status`` says what happened. ``one_product``: rank with every coarse index
        in one int8 product a frame (``Ranking``); False: one product per index (kept for
        ``scripts/bench_ranking.py``). ``segments``: the map's (``core/map/segments.py``;
        None: the store's own places), as ``MPFEngine`` honours them."""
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
        segments = store.places() if segments is None and hasattr(store, 'places') else segments
        self.segments = None if segments is None or segments.trivial else segments
        self.candidates, self.beam = int(candidates), int(beam)
        # the window model (paper preset) has no calibrated confidence to widen on
        self.wide_candidates = max(self.candidates, int(wide_candidates)) \
            if config.motion_model == 'speed' else self.candidates
        t0 = time.perf_counter()
        state, key = self._cached_state(store, cache_dir, coarse_dims)
        self.rows = Rows(store, self.methods, state=state_part(state, 'rows.'))
        # one coarse index per descriptor the methods use (CNN-D shares the CNN's): each
        # method's own nearest templates are in the set, as its own best template is what
        # the fusion rule and the observation's range are taken from
        # (CNN-D alone has none: its candidates are the sample and the live states)
        kinds = [m for m in ('cnn', 'hog', 'sad') if m in self.methods]
        build = key is not None and state is None  # fitted here and cached afterwards

        def index(m: str) -> CoarseIndex:
            part = state_part(state, f'coarse.{m}.')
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
            from mpf_ros.core.map import fast_cache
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
        self.ranking = Ranking(ranked, bool(one_product)) if ranked else None
        self._table = None  # the rankings' (k + 1, N) buffer (active_set)
        for m in store.descriptors:  # the passes above read the whole map once
            store.stored(m).release()
        rng = np.random.default_rng(seed)
        self._perm = rng.permutation(n)
        self._sample_size = min(n, int(sample))
        self.sample = np.sort(self._perm[:self._sample_size])
        m = len(self.methods)
        self._view = motion.for_store(store, config)
        self.window = None
        if config.motion_model == 'speed':
            self._filter = SparseFilter(n, config, self.segments)
        else:
            self._filter = None
            self.window = SparseWindow(n, config, self.segments)
        self._keep = np.zeros((config.s_max, m))
        self._weights = np.ones(config.s_max)  # frames of evidence of each buffered frame
        self._hindsight = new_hindsight(config) if self._filter is not None else None
        if self._hindsight is not None:  # a place mapped twice is not a revision
            self._hindsight.places = self.segments
        self._ts = config.template_standardise
        if self._ts:
            # per method and template: over the frames it was sampled in, the sums of
            # d - mu_f, d and d^2, and their count (see standardise)
            self._sums = np.zeros((4, m, n))
        self.reset()
        self.last_active = 0

    def reset(self) -> None:
        self.frame = -1
        self._count = 0
        self._evidence_seen = 0.0  # frames of evidence since the reset (accept_min_evidence)
        self.confidence_evidence = 1.0  # as MPFEngine.confidence_evidence
        self._previous = None  # the previous frame's match (accept_continuity)
        self._last = None  # the newest localized frame's scores (belief)
        if self._hindsight is not None:
            self._hindsight.reset()
        self.rows.reset()
        self._tracked = np.empty(0, np.int64)
        self._far = np.empty(0, np.int64)
        self._hubs = np.empty(0, np.int64)
        self._coarse_now = {}
        self.last_confidence = 0.0
        self._hub_sum = np.zeros(self.n)
        self._hub_count = np.zeros(self.n)
        if self._filter is not None:
            self._filter.reset()
        if self.window is not None:
            self.window.reset()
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
            # means and of the regression's cross products (``standardise``)
            self._cv = np.zeros((len(self.methods), 2, self.n))
            self._cvt = np.zeros((len(self.methods), 3))

    def _cached_state(self, store, cache_dir, coarse_dims: int):
        """``(arrays of a cache entry or None, the entry's key or None)``."""
        self.cache_status = ''
        if cache_dir is None:
            return None, None
        from mpf_ros.core.map import fast_cache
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
        return self.frame + 1

    @property
    def evidence_seen(self) -> float:
        """Frames of evidence since the reset (``MPFEngine.evidence_seen``)."""
        return self.window.evidence_seen if self.window is not None else self._evidence_seen

    # -- which templates -------------------------------------------------------------------
    def active_set(self, q, desc) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(active templates sorted, mask of the sampled ones, mask of those that are only
        in the sample)``."""
        # each method's own nearest templates, and the nearest by all of them together (the
        # sum of the methods' standardised similarities: what the fused emission rewards)
        # more of them while the filter is unsure (WIDE_CANDIDATES)
        wanted = self.candidates if self.last_confidence >= WIDEN_BELOW else \
            self.wide_candidates
        per = max(1, wanted // (len(self.coarse) + 1))
        everything = [] if self.ranking is None else self.ranking.scores(
            [c.query_feature(q, desc) for c in self.ranking.indices])
        scores = everything[:len(self.coarse)]
        # kept for template standardisation: a template's coarse similarity is known every
        # frame, its exact distance only in the frames it is scored in (``standardise``)
        self._coarse_now = {c.method: x for c, x in zip(self.coarse, scores)}
        scores = [x for x in scores if x is not None]
        # the ends of each method's range over all N (eq. 2's maximum, and CNN-D's minimum):
        # the templates the coarse indices put farthest from this frame, and CNN-D's nearest
        # and farthest by its own index
        ends = []
        if self.cnnd_index is not None:
            x = everything[-1]
            ends += [top_k(x, EXTREMES), top_k(x, EXTREMES, largest=False)]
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
            top = top_rows(table, per) if per < table.shape[1] else np.arange(table.shape[1])
            if EXTREMES > 0 and self.range_ends:  # each index's farthest
                ends.append(np.arange(self.n) if EXTREMES >= self.n else
                            top_rows(table[:k], EXTREMES, largest=False))
        # the sample walks through a fixed random order of the map, a new block every frame:
        # an unbiased sample each frame, and every template visited every N / sample frames
        s, n = self._sample_size, self.n
        start = ((self.frame + 1) * s) % n
        block = self._perm[start:start + s]
        if block.shape[0] < s:
            block = np.concatenate([block, self._perm[:s - block.shape[0]]])
        self.sample = np.sort(block)
        others = np.concatenate([top, self._tracked, self._far, self._hubs] + ends)
        idx = np.unique(np.concatenate([self.sample, others]))
        in_sample = members(idx, self.sample)
        pure = in_sample & ~members(idx, others)
        return idx, in_sample, pure

    # -- observation -----------------------------------------------------------------------
    def standardise(self, i: int, d: np.ndarray, idx: np.ndarray, in_sample: np.ndarray,
                     steady: np.ndarray):
        """Template standardisation (``MPFEngine.standardise_templates``) from the frames a
        template was in the *sample* (not the frames it was a candidate in: those are the
        frames where it looked like the query, a biased view of its statistics).

        With ``mu_f`` the frame's mean distance over the map (estimated from the sample), a
        template's mean over all frames is ``E_all[mu] + E_vis[d - mu]``, ``E_vis`` over the
        frames it was sampled in; a template not sampled yet takes the frame's mean (its
        residual is 0). Its variance over the frames is its visits' own variance, shrunk
        towards the pooled variance of all templates' visits by a prior whose worth in
        visits is estimated from how much the templates' variances differ
        (``template_variance``, ``prior_visits``; no shrinking when every template is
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
        t = self.frame + 1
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
        m2 = t * self.template_variance(i, idx)
        w0 = self.config.template_prior
        mean_eff = (t * mean_c + w0 * mu) / (t + w0)
        var_eff = (m2 + w0 * var) / (t + w0)
        std = np.sqrt(var_eff)
        return np.where(std > 1e-12, (d - mean_eff) / np.where(std > 1e-12, std, 1.0), 0.0)

    def template_variance(self, i: int, idx: np.ndarray) -> np.ndarray:
        """Each template's variance over the frames (method ``i``, templates ``idx``): its
        visits' own, with a prior worth ``prior_visits`` visits (times ``1 - sample / N``:
        none when every template is sampled every frame, exact) of the pooled variance of
        all templates' visits (before any template has two visits: the frames' variance
        over the map)."""
        s = self._sums[:, i]
        n_vis = s[2, idx]
        pool, df = self._pool[i]
        pooled = pool / df if df > 0 else self._t3[i] / (self.frame + 1)
        w = self.prior_visits(i) * (1.0 - self._sample_size / self.n)
        weight = n_vis + w
        return np.where(weight > 0, (_squared_deviations(s[:, idx]) + w * pooled)
                        / np.where(weight > 0, weight, 1.0), pooled)

    def prior_visits(self, i: int) -> float:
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
        """Add this frame's estimate of ``tau^2`` for method ``i`` (``prior_visits``) from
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
        """The fusion rule of ``core/sequence/fusion.py`` with template indices (not positions in the
        active set) as the rules' "best index"."""
        return RULES[self.config.fusion](obs, self.methods, self.config.r_window, index=idx)

    # -- one frame -------------------------------------------------------------------------
    def step(self, desc) -> MatchResult:
        cfg = self.config
        view_change = self._view.update(desc['sad']) if self._view is not None else None
        q = self.rows.prepare(desc)
        idx, in_sample, pure = self.active_set(q, desc)
        self.last_active = int(idx.shape[0])
        self.frame += 1
        dist = self.rows.distances(q, idx)
        # templates scored for reasons that do not depend on this frame (the sample, the
        # hubs chosen before it): their distances are fair samples of their statistics
        steady = in_sample | members(idx, self._hubs)
        obs = np.empty((len(self.methods), idx.shape[0]))
        far = []
        closeness = np.zeros(int(in_sample.sum()))
        for i, m in enumerate(self.methods):
            d = np.asarray(dist[m], np.float64)
            ds = d[in_sample]
            closeness += (ds.mean() - ds) / (ds.std() + 1e-12)
            if self._ts:
                d = self.standardise(i, d, idx, in_sample, steady)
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
        if self.window is not None:
            # a template outside the active set: a typical template of this frame (the
            # median emission of the sample's templates outside the candidates and beam)
            typical = emission[pure] if pure.any() else emission[in_sample]
            col = SparseColumn(idx, emission, float(np.median(typical)) if typical.size
                               else floor, self.n)
            result = self.window.push(col, keep)
            self.confidence_evidence = self.window.confidence_evidence
            self._track_from(self.window.final if result.localized else col)
            return result
        slot = self.frame % cfg.s_max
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
            return MatchResult(frame=self.frame, status=NOT_LOCALIZED)
        pos = int(np.argmax(final))
        path, speeds = self._filter.backtrack(pos, self._count)
        order = [(self.frame - self._count + 1 + i) % cfg.s_max for i in range(self._count)]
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
            self._hindsight, self.frame, match, path, evidence,
            cfg.past_gate(self._evidence_seen))
        self.confidence_evidence = conf_evidence
        confidence = self.last_confidence = self._confidence(final, idx, pure, pos,
                                                              conf_evidence)
        self._last, self._newest = (final, idx, pure, conf_evidence), (idx, emission)
        previous, self._previous = self._previous, match
        return localized_result(cfg, self.frame, match, quality, confidence, path,
                                self._keep[order], speeds[-1], self._evidence_seen, previous,
                                revision_rate=rate, off_route=self._off_probability(),
                                places=self.segments)

    def frame_evidence(self, template: int) -> float:
        """``MPFEngine.frame_evidence`` over the newest frame's active templates."""
        idx, emission = getattr(self, '_newest', (None, None))
        return float('nan') if idx is None else frame_evidence(
            emission, template, self.config.confidence_radius, self.segments, idx)

    def _off_score(self) -> float:
        return -np.inf if self._filter is None or self._filter.off is None else \
            self._filter.off.score

    def _off_probability(self) -> float:  # over all N templates and the off-route state
        final, idx, pure, evidence = self._last
        scale, top = evidence / self.config.confidence_temperature, final.max()
        rest = rest_weight(np.exp((final[pure] - top) * scale), idx.shape[0], self.n)
        return off_probability(final, self._off_score(), scale, (self.n - idx.shape[0]) * rest)

    def belief(self) -> Belief | None:
        """The newest frame's posterior over all N templates (``posterior.Belief``): the
        active set's exactly, every other template at the weight its confidence gives it
        (``confidence.rest_weight``); None before the first localized frame."""
        cfg = self.config
        if self.window is not None:
            col = self.window.final
            if col is None:
                return None
            scale = self.window.confidence_evidence / cfg.confidence_temperature
            top = float(col.values.max()) if col.values.size else float(col.fill)
            logw = np.full(self.n, (col.fill - top) * scale if col.n_fill > 0 else -np.inf)
            logw[col.idx] = (col.values - top) * scale
            return Belief.from_log(logw, segments=self.segments)
        if self._last is None:
            return None
        final, idx, pure, evidence = self._last
        scale = evidence / cfg.confidence_temperature
        z = np.exp((final - final.max()) * scale)
        w = np.full(self.n, rest_weight(z[pure], idx.shape[0], self.n))
        w[idx] = z
        return Belief(w, segments=self.segments, off=(self._off_score() - final.max()) * scale)

    def _window_mode(self, final, idx, pure, evidence) -> int:
        cfg = self.config
        return sparse_window_mode(final, idx, pure, evidence, self.n, cfg.confidence_radius,
                                  cfg.confidence_temperature, self.segments)

    def _confidence(self, final, idx, pure, pos, evidence) -> float:
        cfg = self.config
        return sparse_posterior_confidence(final, idx, pure, pos, evidence, self.n,
                                           cfg.confidence_radius, cfg.confidence_temperature,
                                           self.segments, self._off_score())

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
        if self.frame % HUB_EVERY == 0:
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


def resolve_search(search: str, n_templates: int, config: EngineConfig) -> str:
    """``'exact'``, ``'fast'``, or ``'auto'``: fast from ``AUTO_FROM`` templates on."""
    if search not in ('exact', 'fast', 'auto'):
        raise ConfigError(f"search: expected 'exact', 'fast' or 'auto', got {search!r}")
    if search == 'auto':
        return 'fast' if n_templates >= AUTO_FROM and not config.contrast_window else 'exact'
    return search

"""The MPF engine: distances -> observations -> fused emission -> dynamic-length Viterbi.

Streaming (``MPFEngine.step``, one frame at a time over a ring buffer of ``s_max`` emission
columns) and batch (``run_batch``) share one code path, so they give identical results.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Mapping

import numpy as np

from mpf_ros.core.config import EngineConfig
from mpf_ros.core.errors import ConfigError, MapCompatibilityError
from mpf_ros.core.sequence.fusion import RULES
from mpf_ros.core.decide.posterior import Belief
from mpf_ros.core.decide.confidence import (continues, discounted, hindsight_evidence,
                                          new_hindsight, posterior_confidence,
                                          sequence_quality, window_mode)
from mpf_ros.core.sequence.hmm import (SpeedFilter, column_quality, local_contrast,
                                       normalise_observation, normalise_robust, ratio_at,
                                       step_costs, viterbi)
from mpf_ros.core.describe.cnn import CNNDMatcher, CNNMatcher
from mpf_ros.core.describe.hog import HOGMatcher
from mpf_ros.core.describe.sad import SADMatcher
from mpf_ros.core.sequence.offroute import frame_evidence, off_probability
from mpf_ros.core.sequence.motion import evidence_weight, local_ceiling, move_cost, stop_cost

NOT_LOCALIZED = 'not_localized'
LOCALIZED = 'localized'


@dataclass(frozen=True)
class MatchResult:
    """The answer for one query frame.

    Attributes
    ----------
    frame : index of the query frame in the traverse (0-based).
    status : ``'localized'``, or ``'not_localized'`` before ``s_min`` frames have arrived
        (then ``template`` is -1 and ``quality`` is NaN).
    template : matched template index, the Viterbi state of the newest frame.
    quality : sequence quality (REFERENCE.md section 3): the mean over the path of
        ``value at the path / largest value outside +-R``; LOWER is better. With
        ``quality_measure='sequence'`` it is ``exp(-margin)`` of the best whole path
        (``sequence_quality``), and with ``stationary_discount`` > 0 it is then raised to the
        share of distinct templates on the path (``discount_stationary``).
    accepted : ``quality <= accept_threshold`` (``accept_on='quality'``, the paper) or
        ``confidence >= accept_confidence`` (``accept_on='confidence'``, robust preset).
    confidence : posterior probability in [0, 1] that the robot is within +-R templates of
        ``template`` (``confidence.posterior_confidence``; HIGHER is better; NaN when not localized),
        discounted like the quality when the path stood still.
    speed : templates per frame of the newest state: the speed class of the velocity-state
        model, or the path's last step for the paper's window model (NaN when not
        localized).
    sequence_length : tau, the number of frames the Viterbi ran over.
    vote_weights : per method, the fraction of the tau frames of the sequence whose emission
        used that method (1.0 everywhere without fusion; MPF drops one method per frame).
    path : the Viterbi path over the sequence, oldest first.
    continues : the match continues the previous frame's match at ``speed``, to within one
        template (``continues``); False for the first match after a start, a reset or a frame
        that was not localized. With ``accept_continuity`` only such a match is accepted.
    revision_rate : with ``hindsight_frames`` > 0, the share of the recent matches that
        hindsight revised (``Hindsight``), by which the confidence was discounted; NaN when
        off.
    verified : geometric verification (``core/decide/verify.py``, ``verify``) confirmed the match
        within ``verify.PEAK_RADIUS`` templates of where the engine put it: it is then
        accepted, at the verified shift. A confirmed path whose shift lies further is reported
        at that shift, neither verified nor accepted (``decision.decide``).
    verify_ratio : the path's inlier sum over the decoys' 99th percentile on this traverse
        (``Verdict.ratio``; verified from ``verify.MARGIN`` on); NaN when not verified at all.
    interval_low, interval_high : the templates ``[template - r, template + r]`` that hold
        the true place with probability ``posterior.INTERVAL_LEVEL`` by the posterior the
        confidence reads (``decision.decide``); -1 when not localized, or without a
        posterior (SeqSLAM).
    off_route : the robot is more likely at none of the map's places than at any of them
        (``core/sequence/offroute.py``): a detour, a stretch the map lacks; nothing is
        accepted then. ``off_route_probability`` is that posterior probability (0 without
        the off-route state, as in the paper preset; NaN when not localized).
    """

    frame: int
    status: str
    template: int = -1
    quality: float = float('nan')
    accepted: bool = False
    sequence_length: int = 0
    vote_weights: Mapping[str, float] = field(default_factory=dict)
    path: tuple[int, ...] = ()
    confidence: float = float('nan')
    speed: float = float('nan')
    continues: bool = False
    revision_rate: float = float('nan')
    verified: bool = False
    verify_ratio: float = float('nan')
    interval_low: int = -1
    interval_high: int = -1
    off_route: bool = False
    off_route_probability: float = float('nan')

    @property
    def localized(self) -> bool:
        return self.status == LOCALIZED


def build_matchers(descriptors, methods: Iterable[str],
                   cnnd_grid: tuple[int, int] | None = None, hog_storage: str = 'int8',
                   products: str = 'torch'):
    """Distance functions over the reference descriptors, one per method (in ``methods`` order).
    ``products``: what multiplies HOG and CNN (``HOGMatcher``): ``'torch'`` or
    ``'onnxruntime'`` (no torch in the process).

    ``descriptors``: a mapping of ``(N, ...)`` arrays, or a ``TemplateStore`` (then HOG and
    CNN are read from the map a chunk of rows at a time, never decoded whole: a compact map
    of 100 000 templates would otherwise need 2.4 GB of float32 HOG on the way).
    """
    out = {}
    store = None
    if hasattr(descriptors, 'stored'):
        store, descriptors = descriptors, descriptors.descriptors
    for m in methods:
        if m not in descriptors:
            raise MapCompatibilityError(
                f'method {m!r} requested but the map holds only {sorted(descriptors)}')
        if store is None:
            t = descriptors[m]
        elif m in ('hog', 'cnn'):
            t = store.stored(m)
        else:
            t = store.stored(m).array()
        if m == 'sad':
            out[m] = SADMatcher(t)
        elif m == 'hog':
            out[m] = HOGMatcher(t, hog_storage, products=products)
        elif m == 'cnn':
            out[m] = CNNMatcher(t, products=products)
        elif m == 'cnnd':
            if cnnd_grid is None:
                raise MapCompatibilityError('cnnd needs the feature-map grid size of the map')
            out[m] = CNNDMatcher(t, cnnd_grid)
        if store is not None:
            store.stored(m).release()
    return out


class MPFEngine:
    """Streaming MPF over N templates.

    Parameters
    ----------
    n_templates : N.
    config : engine parameters; ``config.methods`` fixes the order of the distance vectors.
    """

    def __init__(self, n_templates: int, config: EngineConfig,
                 map_steps: np.ndarray | None = None, segments=None) -> None:
        """``segments``: where the map is continuous (``core/map/segments.py``; None: one
        stretch): no step of the sequence model crosses from one segment into the next, and
        the confidence's radius ends at the match's segment. ``map_steps``: how much the map
        changes at each template, in map steps ``(N,)`` (``motion.ViewChange.local``), or
        into it over steps of 1 .. S templates ``(S, N)`` (``motion.span_steps``, what
        ``move_view_span`` charges against; a configuration without it uses row 0, the local
        steps), used by ``move_view_cost``; without it the moving states are never charged."""
        if n_templates < 1:
            raise ConfigError(f'the map must hold at least one template, got {n_templates}')
        if map_steps is not None:
            map_steps = np.asarray(map_steps, np.float64)
            if map_steps.ndim not in (1, 2) or map_steps.shape[-1] != int(n_templates) or \
                    map_steps.size == 0:
                raise ValueError(f'map_steps: expected shape ({n_templates},) or '
                                 f'(S, {n_templates}), got {map_steps.shape}')
            if map_steps.ndim == 2 and not config.move_view_span:
                map_steps = map_steps[0]
        self._local = map_steps
        self._ceiling = local_ceiling(map_steps)
        if segments is not None and segments.n != int(n_templates):
            raise ValueError(f'segments: they cover {segments.n} templates, the engine has '
                             f'{n_templates}')
        self.segments = None if segments is None or segments.trivial else segments
        self.config = config
        self.n = int(n_templates)
        self.methods = config.methods
        self._rule = RULES[config.fusion]
        self._emissions = np.empty((config.s_max, self.n))
        self._keep = np.zeros((config.s_max, len(self.methods)))
        self._weights = np.ones(config.s_max)  # frames of evidence of each buffered frame
        self._col_quality = np.ones(config.s_max)
        self._step_cost = step_costs(config)
        self._hindsight = new_hindsight(config)
        if self._hindsight is not None:
            self._hindsight.places = self.segments
        self._filter = None
        if config.motion_model == 'speed':
            self._filter = SpeedFilter(
                self.n, tuple(v * config.reference_speed for v in config.speed_classes),
                config.v_max, config.speed_change_cost, config.speed_jitter_cost,
                1.0 - 1.0 / config.s_max, config.eps, config.s_max,
                config.speed_free_max * config.reference_speed,
                config.speed_free_min * config.reference_speed,
                config.free_speeds(), segments=self.segments,
                off_level=config.off_route_level)
        self.reset()

    def reset(self) -> None:
        """Empty the ring buffer (a new traverse, or after a long gap)."""
        self._count = 0
        self._frame = -1
        self._final = None
        self._evidence_seen = 0.0  # frames of evidence since the reset (accept_min_evidence)
        # the factor on the newest confidence's score differences (the stationary and the
        # hindsight discounts): what a recomputation at another temperature needs
        self.confidence_evidence = 1.0
        self._previous = None  # the previous frame's match (accept_continuity)
        if self._hindsight is not None:
            self._hindsight.reset()
        m = len(self.methods)
        self._ts_n = 0
        self._ts_mean = np.zeros((m, self.n))
        self._ts_m2 = np.zeros((m, self.n))
        if self._filter is not None:
            self._filter.reset()

    @property
    def frames_seen(self) -> int:
        return self._frame + 1

    @property
    def evidence_seen(self) -> float:
        """Frames of evidence since the reset (each frame 1, or ``min(1, view change)`` with
        ``view_evidence``): what ``accept_min_evidence`` is compared with."""
        return self._evidence_seen

    def observe(self, distances: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Distances of one frame -> ``(emission (N,), keep mask (M,))``."""
        cfg = self.config
        obs = np.empty((len(self.methods), self.n))
        if cfg.template_standardise:
            self._ts_n += 1
        for i, m in enumerate(self.methods):
            d = np.asarray(distances[m], dtype=np.float64)
            if d.shape != (self.n,):
                raise ValueError(f'{m}: expected {self.n} distances, got shape {d.shape}')
            if cfg.template_standardise:
                d = self.standardise_templates(i, d)
            if cfg.contrast_window:
                d = local_contrast(d, cfg.contrast_window)
            if cfg.normalisation == 'robust':
                obs[i] = normalise_robust(d, cfg.eps, cfg.o_thresh, cfg.robust_quantile)
            else:
                obs[i] = normalise_observation(d, cfg.eps, cfg.o_thresh)
        keep = self._rule(obs, self.methods, cfg.r_window)
        if keep.dtype == bool:
            emission = np.log(obs[keep]).sum(axis=0)
        else:  # soft weights
            emission = keep @ np.log(obs)
        return emission, keep

    def standardise_templates(self, i: int, d: np.ndarray) -> np.ndarray:
        """Z-score each template's distance with its running mean and std over the query
        frames so far (current included): a template close to everything (a blank frame, a
        generic view) stops attracting matches. 0 where the std is still 0."""
        mean, m2 = self._ts_mean[i], self._ts_m2[i]
        delta = d - mean
        mean += delta / self._ts_n
        m2 += delta * (d - mean)
        # Shrink towards this frame's statistics over all templates while few frames are in:
        # a prior worth ``template_prior`` frames.
        w0, n = self.config.template_prior, self._ts_n
        mu, var = float(d.mean()), float(d.var())
        mean_eff = (n * mean + w0 * mu) / (n + w0)
        var_eff = (m2 + w0 * var) / (n + w0)
        std = np.sqrt(var_eff)
        return np.where(std > 1e-12, (d - mean_eff) / np.where(std > 1e-12, std, 1.0), 0.0)

    def step(self, distances: Mapping[str, np.ndarray],
             view_change: float | None = None,
             view_change2: float | None = None) -> MatchResult:
        """Add one query frame (its ``(N,)`` distance vector per method) and match it.
        ``view_change``: how much the view changed since the previous frame, in map steps
        (``motion.ViewChange``; None or NaN when unknown), used by ``stop_view_cost``;
        ``view_change2`` the same over two frames (``ViewChange.change2``), used by
        ``stay_view_cost``."""
        emission, keep = self.observe(distances)
        return self.push(emission, keep, view_change, view_change2)

    def push(self, emission: np.ndarray, keep: np.ndarray,
             view_change: float | None = None,
             view_change2: float | None = None) -> MatchResult:
        cfg = self.config
        self._frame += 1
        slot = self._frame % cfg.s_max
        self._emissions[slot] = emission
        self._keep[slot] = keep
        weight = evidence_weight(view_change) \
            if cfg.view_evidence and self._filter is not None else 1.0
        self._evidence_seen += weight
        self._weights[slot] = weight
        if self._filter is None:  # the column qualities feed the dynamic sequence start
            self._col_quality[slot] = column_quality(emission, cfg.r_window)
        else:
            self._filter.step(
                emission, stop_cost(cfg.stop_view_cost, view_change), weight,
                move_cost(cfg.move_view_cost, view_change, self._local,
                          ceiling=self._ceiling),
                stop_cost(cfg.stay_view_cost, view_change2))
        self._count = min(self._count + 1, cfg.s_max)
        if self._count < cfg.s_min:
            self._previous = None
            return MatchResult(frame=self._frame, status=NOT_LOCALIZED)
        order = [(self._frame - self._count + 1 + i) % cfg.s_max for i in range(self._count)]
        scores = em = None
        if self._filter is not None:  # no dynamic start: the memory fades instead
            start = 0
            final = self._filter.final()
            path, speeds = self._filter.backtrack(int(np.argmax(final)), self._count)
            speed = float(speeds[-1])
            if cfg.match_by_window(speed, view_change):
                # the posterior's best window, scored at the best path's own discount
                _, evidence = discounted(cfg, path, 1.0, self._weights[order], speed)
                best = window_mode(final, cfg.confidence_radius,
                                   cfg.confidence_temperature, evidence,
                                   segments=self.segments)
                if best != int(path[-1]):
                    path, speeds = self._filter.backtrack(best, self._count)
                    speed = float(speeds[-1])
        else:
            start = self.sequence_start(self._col_quality[order])
            em = self._emissions[order[start:]]
            path, scores = viterbi(em, cfg.v_max, cfg.eps, step_cost=self._step_cost,
                                   segments=self.segments)
            final = scores[-1]
            speed = float(path[-1] - path[-2]) if len(path) > 1 else float('nan')
        match = int(path[-1])
        self._final = final
        if cfg.quality_measure == 'sequence':
            quality = sequence_quality(final, match, cfg.r_window)
        else:
            if cfg.quality_source == 'emission':
                values = self._emissions[order] if em is None else em
            elif scores is not None:
                values = scores
            else:
                raise ConfigError("quality_source 'viterbi' needs motion_model 'window'")
            quality = float(np.mean([ratio_at(values[i], int(path[i]), cfg.r_window)
                                     for i in range(len(path))]))
        quality, evidence = discounted(cfg, path, quality, self._weights[order[start:]], speed)
        conf_evidence, rate = hindsight_evidence(
            self._hindsight, self._frame, match, path, evidence,
            cfg.past_gate(self._evidence_seen))
        self.confidence_evidence = conf_evidence
        off = self.off_score()
        confidence = posterior_confidence(final, match, cfg.confidence_radius,
                                          cfg.confidence_temperature, conf_evidence,
                                          self.segments, off)
        previous, self._previous = self._previous, match
        return localized_result(cfg, self._frame, match, quality, confidence, path,
                                self._keep[order[start:]], speed, self._evidence_seen, previous,
                                revision_rate=rate,
                                off_route=off_probability(final, off, conf_evidence /
                                                          cfg.confidence_temperature),
                                places=self.segments)

    def frame_evidence(self, template: int) -> float:
        """How well the newest frame alone matches ``template`` (``offroute.frame_evidence``:
        ``decision.decide`` holds it against the off-route level); NaN before a frame."""
        if self._frame < 0:
            return float('nan')
        return frame_evidence(self._emissions[self._frame % self.config.s_max], template,
                              self.config.confidence_radius, self.segments)

    def off_score(self) -> float:
        """The off-route state's score at the newest frame (-inf without one)."""
        off = None if self._filter is None else self._filter.off
        return -np.inf if off is None else off.score

    def belief(self) -> Belief | None:
        """The newest frame's posterior over the map (``posterior.Belief``), the one its
        confidence reads; None before the first localized frame."""
        if self._final is None or self._count < self.config.s_min:
            return None
        return Belief.from_scores(self._final, self.confidence_evidence /
                                  self.config.confidence_temperature, self.segments,
                                  self.off_score())

    def final_scores(self) -> np.ndarray:
        """The newest frame's accumulated log score of every template ``(N,)`` (the input of
        the confidence); only valid after a localized result."""
        return self._final

    def sequence_start(self, col_quality: np.ndarray) -> int:
        """Dynamic start (paper eqs. 5, 6) from the buffered columns' qualities, oldest first.

        ``Q_i`` is column i's quality (``hmm.column_quality``); ``dQ_i = Q_i - Q_(i-1)`` for the starts ``i`` that
        leave at least ``s_min`` frames. The sequence starts at ``argmin dQ`` when the drop is
        large enough: ``min dQ <= -q_t`` (rule ``'drop'``, the paper's intent) or
        ``|min dQ| >= q_t`` (rule ``'abs'``, the authors' code); else it uses every column.
        """
        cfg = self.config
        last_start = col_quality.shape[0] - cfg.s_min
        if last_start < 1:
            return 0
        dq = np.diff(col_quality[:last_start + 1])
        i = int(np.argmin(dq))
        q_roc = float(dq[i])
        hit = q_roc <= -cfg.q_t if cfg.dynamic_rule == 'drop' else abs(q_roc) >= cfg.q_t
        return i + 1 if hit else 0


def localized_result(cfg: EngineConfig, frame: int, match: int, quality: float,
                     confidence: float, path, keep: np.ndarray, speed: float,
                     evidence_seen: float = float('inf'),
                     previous: int | None = None,
                     revision_rate: float = float('nan'),
                     off_route: float = 0.0, places=None) -> MatchResult:
    """A localized ``MatchResult``: acceptance by the configured rule (and not before
    ``accept_min_evidence`` frames of evidence, ``evidence_seen``; with ``accept_continuity``
    only when the match continues ``previous``, the previous frame's match), vote weights
    from the sequence's keep masks ``keep`` ``(tau, M)`` (the exact and the fast path alike).
    ``off_route``: the posterior probability of the off-route state; above one half the
    robot is reported off the route, and nothing is accepted."""
    kept = keep.mean(axis=0)
    if cfg.fusion == 'weighted':
        kept = kept / len(cfg.methods)
    accepted = confidence >= cfg.accept_confidence if cfg.accept_on == 'confidence' \
        else quality <= cfg.accept_threshold
    accepted = accepted and cfg.past_gate(evidence_seen)
    cont = continues(previous, match, speed, places)
    accepted = accepted and (cont or not cfg.accept_continuity)
    off = off_route > 0.5
    accepted = accepted and not off
    return MatchResult(
        frame=frame, status=LOCALIZED, template=match, quality=quality,
        accepted=bool(accepted), sequence_length=len(path),
        vote_weights={m: float(kept[i]) for i, m in enumerate(cfg.methods)},
        path=tuple(int(p) for p in path), confidence=confidence, speed=float(speed),
        continues=cont, revision_rate=float(revision_rate), off_route=bool(off),
        off_route_probability=float(off_route))


#: The key of ``query_distances``-style dicts that holds the ``(n_frames,)`` view changes.
VIEW_CHANGE = 'view_change'
#: ... and the one that holds the view changes over two frames (``stay_view_cost``).
VIEW_CHANGE2 = 'view_change2'
#: ... and the one that holds the map's local steps ``(N,)`` (``motion.ViewChange.local``).
MAP_STEPS = 'map_steps'


def engine_for(distances: Mapping[str, np.ndarray], config: EngineConfig) -> 'MPFEngine':
    """A fresh engine for precomputed distances (with their ``MAP_STEPS`` when there)."""
    n = distances[config.methods[0]].shape[1]
    return MPFEngine(n, config, distances.get(MAP_STEPS))


def frame_inputs(distances: Mapping[str, np.ndarray], methods, i: int):
    """Frame ``i`` of precomputed ``(n_frames, N)`` distances: ``(distances of frame i,
    its view change or None, its view change over two frames or None)``;
    ``distances[VIEW_CHANGE]`` and ``distances[VIEW_CHANGE2]``, when there, hold them."""
    vc, vc2 = distances.get(VIEW_CHANGE), distances.get(VIEW_CHANGE2)
    return {m: distances[m][i] for m in methods}, (None if vc is None else float(vc[i])), \
        (None if vc2 is None else float(vc2[i]))


def run_batch(distances: Mapping[str, np.ndarray], config: EngineConfig) -> list[MatchResult]:
    """Batch API: ``distances[m]`` is ``(n_frames, N)`` (and optionally
    ``distances[VIEW_CHANGE]`` ``(n_frames,)`` and ``distances[MAP_STEPS]`` ``(N,)``);
    returns one result per frame."""
    methods = config.methods
    n_frames = distances[methods[0]].shape[0]
    engine = engine_for(distances, config)
    return [engine.step(*frame_inputs(distances, methods, i)) for i in range(n_frames)]

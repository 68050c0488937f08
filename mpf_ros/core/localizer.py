"""The whole per-frame pipeline over a loaded map: image -> descriptors -> distances -> match.

This is what the ROS node wraps; it is also what ``evaluate`` runs, so the two agree.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Mapping

import numpy as np

from mpf_ros.core.sequence import motion
from mpf_ros.core.config import EngineConfig
from mpf_ros.core.sequence.engine import MatchResult, MPFEngine, build_matchers
from mpf_ros.core.errors import MapCompatibilityError
from mpf_ros.core.describe.extractor import Descriptors, FeatureExtractor
from mpf_ros.core.sequence.fast import FastEngine, resolve_search
from mpf_ros.core.sequence.seqslam import SeqSLAMConfig, SeqSLAMEngine
from mpf_ros.core.describe.runtime import installed, resolve as resolve_runtime
from mpf_ros.core.map.store import TemplateStore
from mpf_ros.core.decide.decision import decide
from mpf_ros.core.decide.verify import Verdict, Verifier

log = logging.getLogger('mpf_ros')


class Localizer:
    """Matches query frames against a ``TemplateStore``.

    Parameters
    ----------
    store : the reference map.
    config : engine parameters; ``config.methods`` must be held by the map.
    device : ``'cpu'`` or ``'cuda'`` for the CNN (the map's own value otherwise).
    extractor : an existing extractor to share (it is checked against the map).
    baseline : ``'seqslam'`` runs the SeqSLAM baseline instead of MPF.
    hog_storage : ``'int8'`` (fast, default) or ``'float32'`` (exact) HOG matching.
    load_extractor : build the feature extractor (the CNN) now; with False it is built on the
        first ``process`` call (descriptor-only use, as ``evaluate`` on stored descriptors).
    threads : intra-op threads of the CNN's runtime (None: the map's; 0: the runtime's
        default).
    runtime : what runs the CNN, ``'auto'`` (the fastest installed), ``'torch'``,
        ``'onnxruntime'`` or ``'openvino'`` (``core/describe/runtime.py``; None: auto).
    check_frame_aspect : refuse frames whose aspect ratio is not the map's reference frames'
        (``TemplateStore.check_frame``, raises ``ImageError``); on by default.
    search : ``'exact'`` (every template every frame), ``'fast'`` (a candidate set per frame,
        ``core/sequence/fast.py``) or ``'auto'`` (fast from ``fast.AUTO_FROM`` templates on).
    fast_options : ``candidates``, ``sample``, ``beam``, ``coarse_dims``, ``wide_candidates``
        (and ``control_variate``) of the fast path, and ``cache_dir``, where it caches the
        index it derives from the map (``core/map/fast_cache.py``; none by default).
    """

    def __init__(self, store: TemplateStore, config: EngineConfig, device: str | None = None,
                 extractor: FeatureExtractor | None = None, baseline: str | None = None,
                 hog_storage: str = 'int8', load_extractor: bool = True,
                 threads: int | None = None, check_frame_aspect: bool = True,
                 search: str = 'exact', fast_options: Mapping | None = None,
                 runtime: str | None = None) -> None:
        self.store = store
        self.check_frame_aspect = check_frame_aspect
        self.config = config
        methods = ('sad',) if baseline == 'seqslam' else config.methods
        missing = [m for m in methods if m not in store.descriptors]
        if missing:
            raise MapCompatibilityError(
                f'the map holds methods {list(store.methods)}, but {missing} were requested')
        self.methods = methods
        self._device = device
        self._threads = threads
        self._runtime = runtime
        #: what multiplies HOG and CNN: torch's kernels when the CNN runs on torch (one thread
        #: pool), else ONNX Runtime's and NumPy's, so that the process never imports torch
        self.products = 'torch' if runtime_of(store.extractor.cnn, runtime, device) == 'torch' \
            or not installed('onnxruntime') else 'onnxruntime'
        self.extractor = None
        if extractor is not None or load_extractor:
            self.load_extractor(extractor)
        self.search = 'exact' if baseline else resolve_search(search, store.n_templates, config)
        self.fast = None
        if self.search == 'fast':
            self.matchers = {}
            self.fast = self.engine = FastEngine(store, config, **dict(fast_options or {}))
        else:
            self.matchers = build_matchers(store, methods, store.cnnd_grid, hog_storage,
                                           self.products)
        if self.fast is not None:
            pass
        elif baseline == 'seqslam':
            self.engine = SeqSLAMEngine(store.n_templates, SeqSLAMConfig())
        elif baseline:
            raise MapCompatibilityError(f"baseline: expected 'seqslam', got {baseline!r}")
        else:
            # the exact path's motion cue (the fast path keeps its own)
            self.view = motion.for_store(store, config)
            self.engine = MPFEngine(store.n_templates, config,
                                    None if self.view is None else self.view.map_steps,
                                    segments=store.places())
        if not isinstance(self.engine, MPFEngine):
            self.view = None
        self.verifier = None
        #: why the map's matches are not verified ('' when they are, or not asked for)
        self.unverified_reason = ''
        if config.verify and not baseline:
            cells = store.verification
            if cells is None:
                self.unverified_reason = (
                    'the map holds no verification cells (built before them, or with another '
                    'network than the bundled one): rebuild it with build-map to verify '
                    'matches, or set verify false; running unverified')
            else:  # a descriptor file's cells, in all channels, are projected as build-map does
                self.verifier = Verifier(cells.projected(), store.segmentation)
            if self.unverified_reason:
                log.warning('%s', self.unverified_reason)
        self.timing = {'extract_ms': 0.0, 'match_ms': 0.0, 'verify_ms': 0.0}

    def view_cue(self) -> str:
        """What the view-change motion cue (``core/sequence/motion.py``) does on this map, for logs:
        ``'off'``, ``'on (...)'`` or ``'unavailable (reason)'``."""
        cfg = self.config
        if not motion.uses_view(cfg) or not isinstance(self.engine, (MPFEngine, FastEngine)):
            return 'off'
        view = self.fast._view if self.fast is not None else self.view
        if view is None:
            return ('unavailable (it needs the sad method; methods are '
                    f'{",".join(cfg.methods)})')
        if not np.isfinite(view.step):
            return 'unavailable (the map gives no step: fewer than 2 distinct templates)'
        parts = []
        if cfg.stop_view_cost > 0:
            parts.append(f'stationary states pay up to {cfg.stop_view_cost:g} per frame')
        if cfg.move_view_cost > 0:
            parts.append(f'moving states pay up to {cfg.move_view_cost:g} at a still view')
        if cfg.view_evidence:
            parts.append('evidence by view change')
        return f'on ({"; ".join(parts)}; one map step = {view.step:.1f} SAD grey levels)'

    def load_extractor(self, extractor: FeatureExtractor | None = None) -> FeatureExtractor:
        """Build (or adopt) the feature extractor and check it against the map."""
        if extractor is None:
            ecfg = dataclasses.replace(self.store.extractor, methods=self.methods)
            cnn = ecfg.cnn
            if self._device:
                cnn = dataclasses.replace(cnn, device=self._device)
            if self._threads is not None:
                cnn = dataclasses.replace(cnn, threads=self._threads)
            if self._runtime is not None:
                cnn = dataclasses.replace(cnn, runtime=self._runtime)
            ecfg = dataclasses.replace(ecfg, cnn=cnn)
            extractor = FeatureExtractor(ecfg)
        self.store.check_compatible(extractor.config, extractor.network_identity() or None,
                                    self.methods)
        self.extractor = extractor
        return extractor

    def verification(self) -> str:
        """What verification does on this map, for logs."""
        if self.verifier is not None:
            c = self.verifier.cells
            return (f'on (block {c.block} cells, {c.grid[0]} x {c.grid[1]}, '
                    f'{c.codes.shape[2]} dimensions, {c.nbytes_per_image / 1024:.1f} KB a '
                    'template)')
        return f'off ({self.unverified_reason})' if self.unverified_reason else 'off'

    def reset(self) -> None:
        """Start a new traverse: empty the sequence buffer and the CNN running statistics."""
        self.engine.reset()
        if self.verifier is not None:
            self.verifier.reset()
        for m in self.matchers.values():
            m.reset()
        if self.view is not None:
            self.view.reset()

    def distances(self, desc: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {m: self.matchers[m].distances(desc[m]) for m in self.methods}

    def process_descriptors(self, desc: Descriptors) -> MatchResult:
        t0 = time.perf_counter()
        if self.fast is not None:
            result = self.fast.step(desc)
        elif self.view is not None:
            change = self.view.update(desc['sad'])
            result = self.engine.step(self.distances(desc), change, self.view.change2)
        else:
            result = self.engine.step(self.distances(desc))
        self.timing['match_ms'] = (time.perf_counter() - t0) * 1000.0
        verdict = self.last_verdict = None
        if self.verifier is not None:
            #: the engine's own result of the frame just processed, before verification
            self.last_unverified = result
            #: and what verification said of it (None: not verified this frame)
            verdict = self.last_verdict = self.verify(result, desc.get('cells'))
        belief = self.engine.belief() if result.localized and \
            hasattr(self.engine, 'belief') else None
        return decide(result, belief, verdict, self.config, self.store.n_templates,
                      frame_evidence=getattr(self.engine, 'frame_evidence', None))

    def verify(self, result: MatchResult, cells) -> Verdict | None:
        """What the verifier (``core/decide/verify.py``) says of the engine's path this frame
        (None: nothing to verify); ``decision.decide`` reads it."""
        t0 = time.perf_counter()
        path = result.path if result.localized else ()
        verdict = self.verifier.step(cells, path)
        self.timing['verify_ms'] = (time.perf_counter() - t0) * 1000.0
        return verdict

    def describe(self, rgb: np.ndarray) -> Descriptors:
        """One RGB frame ``(H, W, 3)`` uint8 -> its descriptors (the frame checked against the
        map's camera first). Independent of the matching state: a node may describe the
        next frame while the current one is matched (``process_descriptors``)."""
        if self.extractor is None:
            self.load_extractor()
        if self.check_frame_aspect:
            self.store.check_frame(rgb.shape[1], rgb.shape[0])
        t0 = time.perf_counter()
        desc = self.extractor.extract(rgb)
        self.timing['extract_ms'] = (time.perf_counter() - t0) * 1000.0
        return desc

    def process(self, rgb: np.ndarray) -> MatchResult:
        """One RGB frame ``(H, W, 3)`` uint8 -> its ``MatchResult``."""
        return self.process_descriptors(self.describe(rgb))


def runtime_of(cnn, runtime: str | None, device: str | None) -> str:
    """The runtime the CNN of a map's ``cnn`` config will run on, given the ``runtime`` and
    ``device`` asked for (None: the map's): ``torch`` for a user's TorchScript file, the
    resolved one for the bundled network."""
    if cnn.backbone == 'torchscript':
        return 'torch'
    if cnn.backbone == 'onnx':
        return 'onnxruntime'
    chosen = resolve_runtime(runtime or cnn.runtime, device or cnn.device)
    return chosen if chosen == 'torch' or installed(chosen) else 'torch'  # its fall-back

"""The ``localizer`` lifecycle node: a thin ROS layer over ``mpf_ros.core.localizer``.

Lifecycle: configure loads and validates the map and the models (FAILURE with the reason
logged; the node stays up), activate subscribes and starts publishing, deactivate stops,
cleanup releases the map. Invalid transition requests are answered with success=false
(guard for ros2/rclpy#1209, which otherwise kills the node).

Topics: subscribes ``image_topic`` (sensor_msgs/Image or CompressedImage); publishes
``/mpf/match`` (mpf_ros_msgs/Match, one per processed frame), ``/mpf/position``
(geometry_msgs/PointStamped, accepted matches of a map with x/y positions), ``/mpf/fix``
(sensor_msgs/NavSatFix, for lat/lon maps) and ``/diagnostics`` (1 Hz).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
from lifecycle_msgs.srv import ChangeState
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CompressedImage, Image, NavSatFix
from std_msgs.msg import Empty

from mpf_ros.core.errors import MPFError
from mpf_ros.core.localizer import Localizer
from mpf_ros.core.map.store import TemplateStore
from mpf_ros.ros.outputs import debug_image, pose_message, pose_outputs
from mpf_ros.ros.image_conversion import compressed_to_rgb, image_to_rgb, refusal_kind
from mpf_ros.core.map.fast_cache import default_dir
from mpf_ros.ros.params import (BY_NAME, INITIALPOSE_PERIOD, PARAMS, REMOVED, RESET_TOPIC,
                                compressed, engine_config, removed_in, validate)
from mpf_ros.ros.stamp_gaps import StampGaps

try:
    from mpf_ros_msgs.msg import Match
except ImportError as err:  # pragma: no cover - depends on the install
    raise ImportError('mpf_ros_msgs is not built: run scripts/setup_venv.sh (or colcon build '
                      'the msg_defs package)') from err

NODE_NAME = 'mpf_localizer'


class LocalizerNode(LifecycleNode):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        overrides = set(getattr(self, '_parameter_overrides', {}))
        # what configure refuses: a removed parameter that a parameter file still sets (until
        # a restart), a value of the wrong type (until the parameter is set again)
        self._refused = {n: removed_in([n])[0] for n in sorted(overrides) if n in REMOVED}
        for p in PARAMS:
            self._declare(p)
        for line in self._refused.values():
            self.get_logger().error(line)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._guard_lifecycle_service()
        self._localizer: Localizer | None = None
        self._store: TemplateStore | None = None
        self._match_pub = self._pos_pub = self._fix_pub = self._diag_pub = None
        self._pose_pub = self._initial_pub = self._debug_pub = None
        self._pose_model: dict | None = None
        self._last_initial = -math.inf
        self._sub = None
        self._diag_timer = None
        self._queue: collections.deque = collections.deque(maxlen=2)
        self._cv = threading.Condition()
        self._worker: threading.Thread | None = None
        self._matcher: threading.Thread | None = None
        self._pipelined = False
        self._handoff: collections.deque = collections.deque()  # extracted, to be matched
        self._running = False
        self._reset_counters()

    # -- lifecycle service guard (rclpy#1209) ---------------------------------------------
    def _guard_lifecycle_service(self) -> None:
        service = getattr(self, '_service_change_state', None)
        if service is None:
            return
        original = service.callback

        def guarded(req: ChangeState.Request, resp: ChangeState.Response):
            available = self._state_machine.available_transitions
            ids = {t[0] for t in available}
            labels = {t[1] for t in available}
            ok = req.transition.label in labels if req.transition.label else \
                req.transition.id in ids
            state = self._state_machine.current_state[1]
            if not ok:
                self.get_logger().warning(
                    f'refused transition {req.transition.label or req.transition.id!r} in state '
                    f'{state!r}; available: {sorted(labels)}')
                resp.success = False
                return resp
            try:
                return original(req, resp)
            except Exception as err:  # noqa: BLE001 - never let a request kill the node
                self.get_logger().error(f'transition failed: {err}')
                resp.success = False
                return resp

        service.callback = guarded

    def _declare(self, p) -> None:
        """Declare ``p`` with its descriptor and range; an override of the wrong type is
        refused (configure then fails naming it), never a crash at start-up."""
        d = ParameterDescriptor(description=p.description + (
            f' One of: {", ".join(p.choices)}.' if p.choices else ''))
        if p.range is not None and isinstance(p.default, int) and \
                not isinstance(p.default, bool):
            d.integer_range = [IntegerRange(from_value=p.range[0], to_value=p.range[1], step=0)]
        elif p.range is not None and isinstance(p.default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(p.range[0]),
                                                         to_value=float(p.range[1]), step=0.0)]
        try:
            self.declare_parameter(p.name, p.default, d)
        except Exception as err:  # noqa: BLE001 - a bad value in a parameter file
            self._refused[p.name] = (f'parameter {p.name!r}: expected type {p.type_name} '
                                     f'(default {p.default!r}): {err}')
            self.declare_parameter(p.name, p.default, d, ignore_override=True)

    def _state(self) -> str:
        return self._state_machine.current_state[1]

    def _values(self) -> dict[str, Any]:
        return {p.name: self.get_parameter(p.name).value for p in PARAMS}

    def _on_set_parameters(self, params) -> SetParametersResult:
        values = self._values()
        for p in params:
            if p.name not in BY_NAME:
                continue
            values[p.name] = p.value
            if self._state() in ('inactive', 'active'):
                return SetParametersResult(
                    successful=False,
                    reason=f'{p.name} is read on configure and cannot change while the node is '
                    f'{self._state()}: deactivate and cleanup first')
        try:
            validate(values)
        except (MPFError, ValueError, TypeError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        for p in params:
            self._refused.pop(p.name, None)
        return SetParametersResult(successful=True)

    # -- transitions ----------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        values = self._values()
        try:
            if self._refused:
                raise MPFError('; '.join(self._refused.values()))
            validate(values)
            if not values['map_path']:
                raise MPFError('map_path is empty: set it to a map built with '
                               '`python -m mpf_ros build-map`')
            t0 = time.perf_counter()
            store = TemplateStore.load(values['map_path'])
            loc = Localizer(store, engine_config(values, store.methods), device=values['device'],
                            threads=int(values['cnn_threads']), search=values['search'],
                            runtime=values['cnn_backend'],
                            fast_options={'cache_dir': default_dir()})
            pose_model_ = self._prepare_poses(store, values)
        except Exception as err:  # noqa: BLE001 - report any load failure, stay alive
            self.get_logger().error(f'configure failed: {err}')
            return TransitionCallbackReturn.FAILURE
        self._store, self._localizer = store, loc
        self._pose_model = pose_model_
        # 50 deep (2.5 s at 20 Hz): a subscriber that falls behind for a moment still gets
        # every match (the soak lost 2 of 11836 with 10, the writer overwriting them)
        self._match_pub = self.create_lifecycle_publisher(Match, '/mpf/match', 50)
        if pose_model_ is not None and values['publish_pose']:
            self._pose_pub = self.create_lifecycle_publisher(PoseWithCovarianceStamped,
                                                             '/mpf/pose', 10)
        if pose_model_ is not None and values['initialpose_topic']:
            self._initial_pub = self.create_lifecycle_publisher(
                PoseWithCovarianceStamped, str(values['initialpose_topic']), 1)
        if values['publish_debug_image']:
            self._debug_pub = self.create_lifecycle_publisher(Image, '/mpf/debug_image', 2)
            if store.thumbnails is None:
                self.get_logger().warning('publish_debug_image: the map holds no thumbnails '
                                          '(build-map stores them with --thumbnails): the '
                                          'template side stays empty')
        if store.positions is not None and store.position_kind == 'xy':
            self._pos_pub = self.create_lifecycle_publisher(PointStamped, '/mpf/position', 10)
        elif store.positions is not None and store.position_kind == 'latlon':
            self._fix_pub = self.create_lifecycle_publisher(NavSatFix, '/mpf/fix', 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._queue = collections.deque(maxlen=int(values['queue_size']))
        self.get_logger().info(
            f'configured: map {values["map_path"]} ({store.n_templates} templates, methods '
            f'{",".join(loc.methods)}, network {store.network.get("identity", "-")}'
            + (f' on {loc.extractor.backbone.runtime} (cnn_backend {values["cnn_backend"]})'
               if loc.extractor is not None and loc.extractor.backbone is not None else '')
            + f'), fusion '
            f'{loc.config.fusion}, {store.codec} map, {loc.search} search'
            + (f' (about {loc.fast.candidates} candidates, {loc.fast.sample.shape[0]} sampled '
               f'templates a frame)' if loc.fast is not None else '')
            + f', loaded in {time.perf_counter() - t0:.1f} s; accepting matches with '
            f'{loc.config.acceptance_rule()}')
        if loc.fast is not None:
            self.get_logger().info(f'fast path index: {loc.fast.cache_status}')
        verification = loc.verification()
        if loc.config.verify:
            (self.get_logger().info if loc.verifier is not None else
             self.get_logger().warning)(f'geometric verification {verification}')
        cue = loc.view_cue()
        if cue.startswith('unavailable'):
            self.get_logger().warning(f'view-change motion cue {cue}')
        elif cue != 'off':
            self.get_logger().info(f'view-change motion cue {cue}')
        return TransitionCallbackReturn.SUCCESS

    def _prepare_poses(self, store: TemplateStore, values: dict) -> dict | None:
        model, message = pose_outputs(store, values)
        if message:
            (self.get_logger().info if model is not None else self.get_logger().warning)(message)
        return model

    def _publish_pose(self, msg, result) -> None:
        p = pose_message(self._store, self._pose_model, result, msg.header.stamp,
                         str(self.get_parameter('map_frame').value),
                         int(self._localizer.config.confidence_radius))
        if p is None:
            return
        if self._pose_pub is not None:
            self._pose_pub.publish(p)
        if self._initial_pub is not None:
            now = time.monotonic()
            if now - self._last_initial >= INITIALPOSE_PERIOD:
                self._last_initial = now
                self._initial_pub.publish(p)

    def _publish_debug(self, msg, rgb, result) -> None:
        self._debug_pub.publish(debug_image(self._store, msg.header, rgb, result))

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        values = self._values()
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(values['queue_size']),
                         reliability=ReliabilityPolicy.RELIABLE
                         if values['qos_reliability'] == 'reliable'
                         else ReliabilityPolicy.BEST_EFFORT)
        msg_type = CompressedImage if compressed(values) else Image
        self._localizer.reset()
        self._reset_counters()
        self._running = True
        self._handoff.clear()
        self._pipelined = bool(values['pipeline'])
        self._worker = threading.Thread(target=self._work, name='mpf_worker', daemon=True)
        self._worker.start()
        if self._pipelined:
            self._matcher = threading.Thread(target=self._match_work, name='mpf_matcher',
                                             daemon=True)
            self._matcher.start()
        self._sub = self._subscribe(msg_type, values['image_topic'], qos)
        self._reset_sub = self.create_subscription(Empty, RESET_TOPIC, self._on_reset, 10)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(f'active: listening on {values["image_topic"]} '
                               f'({msg_type.__name__}, {values["qos_reliability"]})')
        return super().on_activate(state)

    def _subscribe(self, msg_type, topic: str, qos):
        """The image subscription, with the middleware's message-lost event counted (samples
        a reliable writer gave up on, or a best-effort link dropped) where it reports it."""
        from rclpy.event_handler import SubscriptionEventCallbacks
        try:
            return self.create_subscription(
                msg_type, topic, self._on_image, qos,
                event_callbacks=SubscriptionEventCallbacks(message_lost=self._on_lost))
        except Exception as err:  # noqa: BLE001 - an rmw without the event: count nothing
            self.get_logger().warning(f'the middleware does not report lost messages ({err}); '
                                      'frames_lost stays 0')
            self._lost_reported = False
            return self.create_subscription(msg_type, topic, self._on_image, qos)

    def _on_reset(self, _msg) -> None:
        self._reset_asked = True  # taken by the thread that matches, before its next frame
        self.get_logger().info(f'{RESET_TOPIC}: the belief is reset at the next frame')

    def _on_lost(self, info) -> None:
        with self._cv:
            self._lost += int(info.total_count_change)
        self.get_logger().warning(f'{info.total_count_change} image(s) lost before reaching '
                                  f'the node ({self._lost} so far)', throttle_duration_sec=5.0)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop()
        with self._cv:  # frames received but not processed: never answered after a restart
            discarded = len(self._queue) + len(self._handoff)
            self._queue.clear()
            self._handoff.clear()
            self._dropped += discarded
        lost = f'{self._lost} lost' if self._lost_reported else 'lost: not reported by the rmw'
        failed = f', {self._failed} FAILED' if self._failed else ''
        # this line's form is what `soak` (and log readers) parse: the stamps' count apart
        self.get_logger().info(f'deactivated after {self._processed} frames '
                               f'({self._dropped} dropped, {self._rejected} rejected, {lost}'
                               f'{failed})')
        if self._gaps.missing:
            self.get_logger().warning(
                f'{self._gaps.missing} frame(s) missing by the image stamps, in '
                f'{self._gaps.gaps} gap(s) (frames_missing_by_stamp: never received)')
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info('cleaned up: map released')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop()
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop()
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _stop(self) -> None:
        if self._sub is not None:
            self.destroy_subscription(self._sub)
            self._sub = None
        if getattr(self, '_reset_sub', None) is not None:
            self.destroy_subscription(self._reset_sub)
            self._reset_sub = None
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        with self._cv:
            self._running = False
            self._cv.notify_all()
        for name in ('_worker', '_matcher'):
            thread = getattr(self, name)
            if thread is not None:
                thread.join(timeout=10.0)
                setattr(self, name, None)

    def _release(self) -> None:
        for name in ('_match_pub', '_pos_pub', '_fix_pub', '_pose_pub', '_initial_pub',
                     '_debug_pub'):
            pub = getattr(self, name)
            if pub is not None:
                self.destroy_lifecycle_publisher(pub)
                setattr(self, name, None)
        if self._diag_pub is not None:
            self.destroy_publisher(self._diag_pub)
            self._diag_pub = None
        self._localizer = None
        self._store = None
        self._pose_model = None
        self._last_initial = -math.inf

    # -- data path ------------------------------------------------------------------------
    def _reset_counters(self) -> None:
        self._received = self._processed = self._dropped = self._rejected = self._lost = 0
        self._failed = 0
        self._accepted = 0
        self._revision_rate = math.nan  # the newest localized frame's (hindsight)
        self._refusal_kinds: dict[str, list] = {}
        self._reset_asked = False
        self._last_refusal = ''
        self._lost_reported = True
        self._latency_ms: collections.deque = collections.deque(maxlen=200)
        self._stamp_latency_ms: collections.deque = collections.deque(maxlen=200)
        self._window_start = time.monotonic()
        self._window_count = 0
        # frames missing upstream, by the images' stamps (stamp_gaps: what neither the queue
        # nor the rmw reports, e.g. a KEEP_LAST reader whose oldest image DDS replaced)
        self._gaps = StampGaps()

    def _on_image(self, msg) -> None:
        with self._cv:
            self._received += 1
            self._gaps.update(_stamp_seconds(msg))
            if len(self._queue) == self._queue.maxlen:
                self._dropped += 1  # deque drops the oldest on append
            self._queue.append((msg, time.monotonic()))
            self._cv.notify_all()  # the worker, not the matcher, waits for the queue

    def _take(self, items: collections.deque):
        """The oldest of ``items`` once there is one (waiting on the condition), ``None`` once
        the node stops; wakes the other waiters (the pipeline's stages wait on each other)."""
        with self._cv:
            while self._running and not items:
                self._cv.wait(0.5)
            if not self._running:
                return None
            item = items.popleft()
            self._cv.notify_all()
            return item

    def _work(self) -> None:
        while True:
            taken = self._take(self._queue)
            if taken is None:
                return
            msg, t_in = taken
            try:
                if not self._pipelined:
                    self._process(msg, t_in)
                    continue
                item = self._extract(msg, t_in)
                if item is None:
                    continue
                with self._cv:  # at most one extracted frame waits for the matcher
                    while self._running and self._handoff:
                        self._cv.wait(0.5)
                    if not self._running:
                        self._dropped += 1  # described, never matched: counted as dropped
                        return
                    self._handoff.append(item)
                    self._cv.notify_all()
            except Exception as err:  # noqa: BLE001 - one bad frame must not stop the node
                self._count_failure(err)

    def _match_work(self) -> None:
        """The second stage (``pipeline``): match the extracted frames in their order."""
        while True:
            item = self._take(self._handoff)
            if item is None:
                return
            try:
                self._finish(*item)
            except Exception as err:  # noqa: BLE001 - one bad frame must not stop the node
                self._count_failure(err)

    def _count_failure(self, err: Exception) -> None:
        with self._cv:
            self._failed += 1
        self.get_logger().error(f'frame failed (internal error, please report): '
                                f'{type(err).__name__}: {err} ({self._failed} so far)',
                                throttle_duration_sec=5.0)

    #: Seconds between two log lines about refusals of the same kind.
    REFUSAL_LOG_PERIOD = 5.0

    def _refuse(self, err: Exception) -> None:
        """Count a skipped frame and name the reason in the log, rate-limited per kind of
        refusal (the message with its numbers masked), so that a camera sending the same bad
        frame at 30 Hz gives one line per period while a new kind of refusal is logged at once.
        """
        self._rejected += 1
        reason = str(err)
        kind = refusal_kind(reason)
        now = time.monotonic()
        entry = self._refusal_kinds.setdefault(kind, [0, -math.inf, 0])  # count, last, muted
        entry[0] += 1
        self._last_refusal = reason
        if now - entry[1] >= self.REFUSAL_LOG_PERIOD:
            muted = f', {entry[2]} like it not logged' if entry[2] else ''
            self.get_logger().warning(f'skipped frame: {reason} ({entry[0]} of this kind{muted}, '
                                      f'{self._rejected} rejected in all)')
            entry[1], entry[2] = now, 0
        else:
            entry[2] += 1

    def _process(self, msg, t_in: float) -> None:
        item = self._extract(msg, t_in)
        if item is not None:
            self._finish(*item)

    def _extract(self, msg, t_in: float):
        """Decode and describe one frame: ``(msg, t_in, rgb, descriptors)``, or ``None`` for a
        refused frame (counted and logged)."""
        try:
            rgb = compressed_to_rgb(msg) if isinstance(msg, CompressedImage) else image_to_rgb(msg)
        except MPFError as err:
            self._refuse(err)
            return None
        loc = self._localizer
        if loc is None:
            return None
        try:
            desc = loc.describe(rgb)
        except MPFError as err:  # e.g. a frame of another camera geometry than the map's
            self._refuse(err)
            return None
        return msg, t_in, rgb, desc

    def _finish(self, msg, t_in: float, rgb, desc) -> None:
        """Match one described frame and publish what it gives."""
        loc, store = self._localizer, self._store
        if loc is None:
            return
        if self._reset_asked:  # /mpf/reset: the belief starts again from this frame
            self._reset_asked = False
            loc.reset()
            self.get_logger().info(f'belief reset on {RESET_TOPIC}: relocalising from frame '
                                   f'{msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d}')
        try:
            result = loc.process_descriptors(desc)
        except MPFError as err:
            self._refuse(err)
            return
        out = Match()
        out.header = msg.header
        out.localized = result.localized
        out.status = 'off_route' if result.off_route else result.status
        out.template_index = result.template
        out.quality = float(result.quality)
        out.accepted = bool(result.accepted)
        out.confidence = float(result.confidence)
        out.speed = float(result.speed)
        out.revision_rate = float(result.revision_rate)
        out.verified = bool(result.verified)
        out.interval_low = int(result.interval_low)
        out.interval_high = int(result.interval_high)
        out.sequence_length = int(result.sequence_length)
        out.frame_index = int(result.frame)
        out.methods = list(loc.methods)
        out.vote_weights = [float(result.vote_weights.get(m, 0.0)) for m in loc.methods] \
            if result.localized else [0.0] * len(loc.methods)
        if result.localized:
            out.template_name = store.names[result.template]
            ts = float(store.timestamps[result.template])
            if math.isfinite(ts):
                out.template_stamp.sec = int(ts)
                out.template_stamp.nanosec = int((ts - int(ts)) * 1e9)
        if self._match_pub is not None:
            self._match_pub.publish(out)
        if result.localized and result.accepted and store.positions is not None:
            x, y = store.positions[result.template]
            if self._pos_pub is not None and np.isfinite([x, y]).all():
                p = PointStamped()
                p.header.stamp = msg.header.stamp
                p.header.frame_id = str(self.get_parameter('map_frame').value)
                p.point.x, p.point.y = float(x), float(y)
                self._pos_pub.publish(p)
            elif self._fix_pub is not None and np.isfinite([x, y]).all():
                f = NavSatFix()
                f.header.stamp = msg.header.stamp
                f.header.frame_id = str(self.get_parameter('map_frame').value)
                f.latitude, f.longitude = float(x), float(y)
                self._fix_pub.publish(f)
            if self._pose_model is not None and (self._pose_pub is not None or
                                                 self._initial_pub is not None):
                self._publish_pose(msg, result)
        if self._debug_pub is not None:
            try:
                self._publish_debug(msg, rgb, result)
            except Exception as err:  # noqa: BLE001 - a drawing problem must not stop matching
                self.get_logger().warning(f'debug image failed: {err}',
                                          throttle_duration_sec=10.0)
        self._processed += 1
        self._accepted += bool(result.accepted)
        if result.localized:
            self._revision_rate = float(result.revision_rate)
        self._window_count += 1
        self._latency_ms.append((time.monotonic() - t_in) * 1000.0)
        now = self.get_clock().now().nanoseconds * 1e-9
        stamp = _stamp_seconds(msg)
        if stamp > 0:
            self._stamp_latency_ms.append((now - stamp) * 1000.0)

    def _publish_diagnostics(self) -> None:
        if self._diag_pub is None:
            return
        now = time.monotonic()
        rate = self._window_count / max(now - self._window_start, 1e-6)
        self._window_start, self._window_count = now, 0
        lat = np.array(self._latency_ms, dtype=float)
        lat = lat[np.isfinite(lat)]
        st = DiagnosticStatus()
        st.name = 'mpf_ros: localizer'
        st.hardware_id = 'camera'
        st.level = DiagnosticStatus.OK
        st.message = 'localizing'
        if self._dropped:
            st.level, st.message = DiagnosticStatus.WARN, 'dropping frames (processing slower ' \
                'than the camera)'
        if self._gaps.missing:
            st.level, st.message = DiagnosticStatus.WARN, 'gaps in the image stamps (see ' \
                'frames_missing_by_stamp)'
        if self._lost:
            st.level, st.message = DiagnosticStatus.WARN, 'images lost in transport (see ' \
                'frames_lost)'
        if self._failed:
            st.level, st.message = DiagnosticStatus.ERROR, 'internal errors on frames (see ' \
                'frames_failed and the log)'
        values = {
            'processing_rate_hz': f'{rate:.2f}',
            'latency_ms_median': f'{np.median(lat):.1f}' if lat.size else 'nan',
            'latency_ms_p95': f'{np.percentile(lat, 95):.1f}' if lat.size else 'nan',
            'frames_received': str(self._received), 'frames_processed': str(self._processed),
            'frames_dropped': str(self._dropped), 'frames_rejected': str(self._rejected),
            'frames_failed': str(self._failed),
            'rejection_kinds': str(len(self._refusal_kinds)),
            'last_rejection': self._last_refusal[:200],
            'frames_lost': str(self._lost) if self._lost_reported else 'not reported',
            'frames_missing_by_stamp': str(self._gaps.missing),
            'stamp_gaps': str(self._gaps.gaps),
            'stamps_backwards': str(self._gaps.backwards),
            'map_templates': str(self._store.n_templates if self._store else 0),
            'frames_accepted': str(self._accepted),
            # hindsight's share of recent matches the engine moved (Match.revision_rate)
            'revision_rate': f'{self._revision_rate:.3f}',
        }
        if self._stamp_latency_ms:
            values['stamp_to_publish_ms_median'] = f'{np.median(self._stamp_latency_ms):.1f}'
        st.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self._diag_pub.publish(arr)


def _stamp_seconds(msg) -> float:
    """An image message's header stamp in seconds (0 when its driver left it unset)."""
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def main(args=None) -> int:
    rclpy.init(args=args)
    node = LocalizerNode()
    try:
        if node.get_parameter('autostart').value:
            if node.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                node.trigger_activate()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

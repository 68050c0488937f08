"""The localizer node's parameters: one table (``PARAMS``) from which the node declares them
(with their descriptors and ranges), checks them, writes ``config/localizer.yaml`` and
docs/node.md (``node_doc``). Everything the engine does beyond these is fixed by the preset.

Parameters that earlier releases had and this one does not are in ``REMOVED``, each with
what replaces it: a parameter file that still sets one fails configure with that message
instead of being ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from mpf_ros.core.config import CNN_RUNTIMES, EngineConfig, engine_config_from_preset
from mpf_ros.core.errors import ConfigError

#: The node's presets (evaluate also has robust-window, for comparison only).
PRESETS = ('robust', 'paper')
#: Seconds between two poses on ``initialpose_topic`` (a relocalisation, not a pose stream).
INITIALPOSE_PERIOD = 10.0
#: std_msgs/Empty on this topic resets the belief (a kidnap the robot knows of, a restart
#: mid-route): the next frame starts a new sequence, as on activation.
RESET_TOPIC = '/mpf/reset'


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    choices: tuple = ()         # the values allowed (strings), when a fixed set
    range: tuple | None = None  # (lowest, highest) allowed, for numbers

    @property
    def type_name(self) -> str:
        return {bool: 'bool', int: 'integer', float: 'double', str: 'string'}[type(self.default)]

    def check(self, value: Any) -> None:
        """Raises ``ConfigError`` naming this parameter, what it expects and what it got."""
        want = type(self.default)
        if want is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, want) or (want is int and isinstance(value, bool)):
            article = 'an' if self.type_name == 'integer' else 'a'
            raise ConfigError(f'{self.name}: expected {article} {self.type_name}, got {value!r}')
        if self.choices and value not in self.choices:
            raise ConfigError(f'{self.name}: expected one of {", ".join(self.choices)}, got '
                              f'{value!r}')
        if self.range is not None and not self.range[0] <= value <= self.range[1]:
            raise ConfigError(f'{self.name}: expected {self.range[0]} .. {self.range[1]}, got '
                              f'{value!r}')


PARAMS: tuple[Param, ...] = (
    Param('map_path', '', 'Template store (.npz) built by `python -m mpf_ros build-map`. '
          'Loaded and checked on configure; the node uses the methods it holds.'),
    Param('image_topic', '/camera/image_raw', 'The camera: sensor_msgs/Image, or '
          'sensor_msgs/CompressedImage when the name ends in /compressed (the image_transport '
          'convention, e.g. /camera/image_raw/compressed).'),
    Param('preset', 'robust', 'robust (velocity-state model, calibrated confidence, '
          'geometric verification: accepted means the match is within the ground-truth '
          'tolerance; precision in-sample and leave-one-dataset-out in docs/results.md) or '
          'paper (the paper\'s method, accepted on its quality). docs/algorithm.md.',
          choices=PRESETS),
    Param('device', 'cpu', 'Where the CNN runs (cuda needs a CUDA build of torch).',
          choices=('cpu', 'cuda')),
    Param('cnn_backend', 'auto', 'What runs the CNN: auto (the fastest installed: '
          'onnxruntime, else torch; the log says which), torch, onnxruntime or openvino (an '
          'ONNX export of the bundled network, made on first use and cached by hash; '
          'docs/algorithm.md). A runtime that is not installed falls back to torch, logged.',
          choices=CNN_RUNTIMES),
    Param('cnn_threads', 1, 'Intra-op threads of the CNN\'s runtime. 1 leaves the other cores '
          'to the camera driver, DDS and the robot\'s own processes (the steadiest latency on '
          '2 cores); 0 = the runtime\'s default (all cores).', range=(0, 256)),
    Param('search', 'auto', 'exact (every template, every frame) | fast (a candidate set per '
          'frame, for large maps; docs/algorithm.md, the map) | auto (fast from 30000 '
          'templates on).', choices=('exact', 'fast', 'auto')),
    Param('pipeline', False, 'Extract the next frame while the current one is matched, on two '
          'threads: raises the frame rate the node keeps up with (on a second core), not the '
          'latency of a frame. Frames stay in order.'),
    Param('qos_reliability', 'reliable', 'QoS reliability of the image subscription.',
          choices=('reliable', 'best_effort')),
    Param('queue_size', 2, 'Frames waiting to be processed (also the subscription\'s history '
          'depth); when full the oldest is dropped and counted in /diagnostics.',
          range=(1, 1000)),
    Param('map_frame', 'map', 'frame_id of the published positions and poses.'),
    Param('publish_pose', True, 'Publish /mpf/pose (geometry_msgs/PoseWithCovarianceStamped) '
          'for each accepted match when the map has x, y positions (a heading too with '
          'build-map --pose-topic); the covariance follows from the match\'s interval '
          '(Match.interval_low .. interval_high: its 95 % bound along the route).'),
    Param('initialpose_topic', '', 'Also publish the pose there (e.g. /initialpose for Nav2 '
          f'relocalisation), at most once every {INITIALPOSE_PERIOD:g} s; \'\' = off.'),
    Param('publish_debug_image', False, 'Publish /mpf/debug_image (sensor_msgs/Image rgb8): '
          'the frame beside the matched template, with the verdict drawn on it.'),
    Param('autostart', False, 'Configure and activate at start-up (no lifecycle manager '
          'needed).'),
)

BY_NAME = {p.name: p for p in PARAMS}

_PRESET = 'fixed by the preset (docs/algorithm.md); to study another value, `python -m mpf_ros ' \
    'evaluate` has it as a flag'
#: Parameters of earlier releases, and what replaces each.
REMOVED: dict[str, str] = {
    **{name: _PRESET for name in (
        'fusion', 's_min', 's_max', 'q_t', 'r_window', 'v_max', 'reference_speed',
        'speed_classes', 'speed_free_min', 'speed_free_classes', 'stop_view_cost',
        'view_evidence', 'move_view_cost', 'move_view_span', 'stay_view_cost',
        'stationary_by_evidence', 'accept_threshold', 'accept_confidence',
        'accept_min_evidence', 'match_on', 'accept_continuity', 'hindsight_frames')},
    'methods': 'the node uses the methods the map holds: build the map with '
               '`build-map --methods`',
    'compressed': 'image_topic: a topic whose name ends in /compressed is subscribed as '
                  'sensor_msgs/CompressedImage',
    'qos_depth': 'queue_size (the subscription\'s history depth is queue_size)',
    'hog_storage': 'none: the node matches HOG as int8 (`evaluate --hog-storage float32` '
                   'measures the exact one)',
    'fast_candidates': 'search (the fast path\'s sizes are fixed; experiments.fast_check '
                       'measures others)',
    'fast_sample': 'search (the fast path\'s sizes are fixed)',
    'fast_beam': 'search (the fast path\'s sizes are fixed)',
    'fast_wide_candidates': 'search (the fast path\'s sizes are fixed)',
    'fast_index_cache': 'the XDG_CACHE_HOME environment variable (the index is kept in '
                        '$XDG_CACHE_HOME/mpf_ros/fast_index)',
    'check_frame_aspect': 'none: frames of another aspect ratio than the map\'s are always '
                          'rejected (another camera or crop)',
    'initialpose_period': f'none: the pose goes to initialpose_topic at most once every '
                          f'{INITIALPOSE_PERIOD:g} s',
}


def removed_in(names) -> list[str]:
    """One message per removed parameter among ``names``, naming what replaces it."""
    return [f'parameter {n!r} was removed: {REMOVED[n]}' for n in sorted(set(names))
            if n in REMOVED]


def validate(values: Mapping[str, Any]) -> None:
    """Check every parameter; raises ``ConfigError`` naming the bad one."""
    for p in PARAMS:
        p.check(values[p.name])
    if not values['image_topic']:
        raise ConfigError('image_topic: expected a topic name, got an empty string')
    topic = values['initialpose_topic']
    if topic and (' ' in topic or topic in ('/mpf/pose', values['image_topic'])):
        raise ConfigError(f'initialpose_topic: expected a topic name other than /mpf/pose and '
                          f'the image topic, got {topic!r}')


def compressed(values: Mapping[str, Any]) -> bool:
    """Whether the image topic carries sensor_msgs/CompressedImage (its name ends in
    /compressed)."""
    return str(values['image_topic']).rstrip('/').endswith('/compressed')


def engine_config(values: Mapping[str, Any], methods) -> EngineConfig:
    """The preset's ``EngineConfig`` over ``methods`` (the map's)."""
    return engine_config_from_preset(str(values['preset']), methods=','.join(methods))


def yaml_text(node_name: str = 'mpf_localizer') -> str:
    """The defaults as a ROS 2 parameter file (what config/localizer.yaml holds)."""
    lines = [f'{node_name}:', '  ros__parameters:']
    for p in PARAMS:
        lines.append(f'    # {p.description}')
        v = p.default
        text = ('true' if v else 'false') if isinstance(v, bool) else \
            repr(v) if isinstance(v, str) else str(v)
        lines.append(f'    {p.name}: {text}')
    return '\n'.join(lines) + '\n'

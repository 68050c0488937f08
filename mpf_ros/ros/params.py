"""The localizer node's parameters: names, defaults, descriptions, and the one conversion into
the core's configuration. ``config/localizer.yaml`` lists the same defaults."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from mpf_ros.core.config import EngineConfig, engine_config_from_preset
from mpf_ros.core.errors import ConfigError


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    runtime: bool = False  # may change while configured / active


PARAMS: tuple[Param, ...] = (
    Param('map_path', '', 'Template store (.npz) built by `python -m mpf_ros build-map`. '
          'Loaded and validated on configure.'),
    Param('image_topic', '/camera/image_raw', 'sensor_msgs/Image topic to localize from '
          '(sensor_msgs/CompressedImage with compressed:=true).'),
    Param('compressed', False, 'Subscribe to sensor_msgs/CompressedImage instead of Image.'),
    Param('preset', 'paper', 'Named engine preset; the parameters below override it.'),
    Param('methods', 'sad,hog,cnn,cnnd', 'Comma-separated subset of sad,hog,cnn,cnnd (the map '
          'must hold them).'),
    Param('fusion', 'mpf', "none | mpf (paper rule) | mpf-code (the authors' later code rule)"),
    Param('s_min', 5, 'Shortest sequence (frames); no match is published before it.'),
    Param('s_max', 20, 'Longest sequence: size of the emission ring buffer (frames).'),
    Param('q_t', 0.1, 'Quality-drop threshold that starts a shorter dynamic sequence.'),
    Param('r_window', 10, 'Templates excluded around the best one in the quality ratio.'),
    Param('v_max', 5, 'Largest forward step in templates per frame (transition window).'),
    Param('accept_threshold', 0.1, 'A match is accepted when its quality (lower is better) is '
          '<= this value.', runtime=True),
    Param('device', 'cpu', 'cpu | cuda: where the CNN runs (cuda needs a CUDA build of torch).'),
    Param('cnn_threads', 1, 'Threads of the CNN forward pass. 1 (default) leaves the other '
          'cores to the camera driver and DDS, which gave the steadiest latency on 2 cores; '
          '0 = torch default (all cores).'),
    Param('hog_storage', 'int8', 'int8 (fast) | float32 (exact) HOG matching.'),
    Param('qos_reliability', 'reliable', 'reliable | best_effort, for the image subscription.'),
    Param('qos_depth', 10, 'History depth of the image subscription.'),
    Param('queue_size', 2, 'Frames waiting for processing; when full the oldest is dropped '
          '(and counted in /diagnostics).'),
    Param('map_frame', 'map', 'frame_id of the published template positions.'),
    Param('autostart', False, 'Configure and activate at start-up (no lifecycle manager '
          'needed).'),
)

BY_NAME = {p.name: p for p in PARAMS}


def engine_config(values: Mapping[str, Any]) -> EngineConfig:
    """Parameter values -> the core's ``EngineConfig`` (raises ``ConfigError`` with the reason).
    """
    return engine_config_from_preset(
        str(values['preset']), methods=str(values['methods']), fusion=str(values['fusion']),
        s_min=int(values['s_min']), s_max=int(values['s_max']), q_t=float(values['q_t']),
        r_window=int(values['r_window']), v_max=int(values['v_max']),
        accept_threshold=float(values['accept_threshold']))


def validate(values: Mapping[str, Any]) -> None:
    """Check every parameter; raises ``ConfigError`` naming the bad one."""
    engine_config(values)
    if values['device'] not in ('cpu', 'cuda'):
        raise ConfigError(f"device: expected 'cpu' or 'cuda', got {values['device']!r}")
    if values['hog_storage'] not in ('int8', 'float32'):
        raise ConfigError(f"hog_storage: expected 'int8' or 'float32', got "
                          f"{values['hog_storage']!r}")
    if values['qos_reliability'] not in ('reliable', 'best_effort'):
        raise ConfigError(f"qos_reliability: expected 'reliable' or 'best_effort', got "
                          f"{values['qos_reliability']!r}")
    if not 1 <= int(values['qos_depth']) <= 1000:
        raise ConfigError(f"qos_depth: expected 1..1000, got {values['qos_depth']}")
    if not 0 <= int(values['cnn_threads']) <= 256:
        raise ConfigError(f"cnn_threads: expected 0..256, got {values['cnn_threads']}")
    if not 1 <= int(values['queue_size']) <= 100:
        raise ConfigError(f"queue_size: expected 1..100, got {values['queue_size']}")
    if not str(values['image_topic']):
        raise ConfigError('image_topic must not be empty')


def yaml_text(node_name: str = 'mpf_localizer') -> str:
    """The defaults as a ROS 2 parameter file (what config/localizer.yaml holds)."""
    lines = [f'{node_name}:', '  ros__parameters:']
    for p in PARAMS:
        lines.append(f'    # {p.description}' + (' (changeable at run time)' if p.runtime
                                                   else ''))
        v = p.default
        text = ('true' if v else 'false') if isinstance(v, bool) else \
            repr(v) if isinstance(v, str) else str(v)
        lines.append(f'    {p.name}: {text}')
    return '\n'.join(lines) + '\n'

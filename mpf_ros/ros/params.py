"""The localizer node's parameters: names, defaults, descriptions, and the one conversion into
the core's configuration. ``config/localizer.yaml`` lists the same defaults."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from mpf_ros.core.config import (EngineConfig, engine_config_from_preset, parse_free_speeds,
                                 parse_speeds)
from mpf_ros.core.errors import ConfigError


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    runtime: bool = False  # may change while configured / active
    dynamic: bool = False  # accepts more than one type (e.g. a string or a bool)


PARAMS: tuple[Param, ...] = (
    Param('map_path', '', 'Template store (.npz) built by `python -m mpf_ros build-map`. '
          'Loaded and validated on configure.'),
    Param('image_topic', '/camera/image_raw', 'sensor_msgs/Image topic to localize from '
          '(sensor_msgs/CompressedImage with compressed:=true).'),
    Param('compressed', False, 'Subscribe to sensor_msgs/CompressedImage instead of Image.'),
    Param('preset', 'robust', 'Named engine preset: robust (velocity-state HMM, calibrated '
          'confidence, verification; docs/algorithm.md) or paper (faithful to the paper). The '
          "parameters below override it; their \"unset\" values ('' or -1) keep the preset's "
          'value.'),
    Param('methods', 'sad,hog,cnn,cnnd', 'Comma-separated subset of sad,hog,cnn,cnnd (the map '
          'must hold them).'),
    Param('fusion', '', "none | mpf (paper rule) | mpf-code (the authors' later code rule) | "
          "weighted; '' = the preset's (paper: mpf)"),
    Param('s_min', -1, 'Shortest sequence (frames); no match is published before it. -1 = the '
          "preset's (5)."),
    Param('s_max', -1, "Longest sequence: size of the emission ring buffer. -1 = the preset's "
          '(20).'),
    Param('q_t', -1.0, "Quality drop that starts a shorter dynamic sequence. -1 = the preset's "
          '(0.1).'),
    Param('r_window', -1, "Templates excluded around the best one in the quality ratio. -1 = "
          "the preset's (10)."),
    Param('v_max', -1, "Largest forward step in templates per frame. -1 = the preset's "
          '(5).'),
    Param('reference_speed', -1.0, 'Templates per camera frame at the usual speed: the unit '
          "of the robust preset's speed classes (which already cover a stopped robot to 5x "
          'the mapping speed, so it rarely needs setting), or the centre of the step penalty '
          "of the window model. -1 = the preset's (1)."),
    Param('speed_classes', '', "Robust preset: the velocity-state model's speed classes, "
          "comma-separated templates per frame in units of reference_speed, e.g. "
          "'0,0.5,1,1.5,2,3' to stop at 3x (classes above 3 are entered only from their "
          "neighbours; docs/algorithm.md). '' = the preset's "
          '(0,1/3,1/2,2/3,1,4/3,3/2,2,3,7/2,4,5).'),
    Param('speed_free_min', -1.0, 'Robust preset: moving speed classes slower than this are '
          'entered only from their neighbouring classes (a robot slows to a crawl through '
          "half speed or starts into it from a stop). 0 = none. -1 = the preset's (0.5)."),
    Param('speed_free_classes', '', "Robust preset: the speed classes a path may change to "
          'from any class at once, comma-separated like speed_classes; every other class '
          '(the crawl 1/3, the thirds 2/3 and 4/3, 5/2 when given, 7/2, 4x and 5x) is entered '
          "only from the classes beside it. 'all' = every class up to 3x. '' = the preset's "
          '(0,1/2,1,3/2,2,3).'),
    Param('stop_view_cost', -1.0, 'Robust preset: log cost per frame for the velocity-state '
          "model's stationary states while the camera's view changes by more than a map step "
          '(a change that large cannot come from a camera that stood still; needs the sad '
          "method). 0 = off. -1 = the preset's (robust 2, paper 0)."),
    Param('view_evidence', '', "Robust preset: on | off (or true | false). 'on' counts each "
          'frame as min(1, view change) frames of evidence and fades the memory by as much (a '
          "stop or a tunnel adds no new view; needs the sad method). '' = the preset's (robust "
          'on, paper off).', dynamic=True),
    Param('move_view_cost', -1.0, 'Robust preset: log cost per frame for the moving states of '
          'a template while the view changed by less than a quarter of what the map changes '
          "there (a still view at a textured place is a stop; needs the sad method). 0 = off. "
          "-1 = the preset's (robust 2, paper 0)."),
    Param('move_view_span', '', "Robust preset: on | off (or true | false). 'on' charges a "
          "moving state against what the map changes over the state's own step into the "
          'template (a path that coasts from a textured place into a stretch where the map '
          "stood still, a station the mapping robot waited at, is charged too). '' = the "
          "preset's (robust on, paper off)."),
    Param('stay_view_cost', -1.0, 'Robust preset: log cost per frame for a stationary state '
          'that was stationary the frame before too while the view changed by more than a map '
          "step over those two frames (a half-speed robot is not held still). 0 = off; -1 = "
          "the preset's (robust 2, paper 0). Needs the sad method."),
    Param('stationary_by_evidence', '', "on | off (or true | false). 'on' counts the frames of "
          'a path that stands still by the evidence they held (a stopped camera adds next to '
          'none), so a stopped robot keeps the confidence it had when it stopped. '
          "'' = the preset's (robust on, paper off)."),
    Param('accept_threshold', -1.0, 'Paper preset: a match is accepted when its quality (lower '
          "is better) is <= this value. -1 = the preset's (0.1).", runtime=True),
    Param('accept_confidence', -1.0, 'Robust preset: a match is accepted when its confidence '
          '(posterior probability of being within +-1 template, higher is better) is >= this '
          "value, 0..1. -1 = the preset's (0.99).", runtime=True),
    Param('accept_min_evidence', -1.0, 'A match is accepted only once the traverse (since the '
          'start or a reset) holds this many frames of evidence (a frame counts min(1, view '
          'change) with view_evidence): over its first few frames a wrong place can match them '
          "all. 0 = from the first match. -1 = the preset's (robust 10, paper 0).",
          runtime=True),
    Param('match_on', '', "path | window | window-at-stop: which template is reported. "
          "'path' the best path's end (the paper's); 'window' the template whose "
          '+-confidence radius window holds the most posterior mass (the report most likely '
          "to be within it); 'window-at-stop' that only while the path stands still and the "
          'view changed by less than the slowest moving class would change it (a stop '
          "between two map frames splits the posterior between them). '' = the preset's "
          "(path in both)."),
    Param('accept_continuity', '', "on | off (or true | false). 'on' accepts only a match "
          "that continues the previous frame's match at the path's speed, to within one "
          'template: a frame at which the estimate jumped is published, not yet accepted. '
          "'' = the preset's (robust on, paper off).", runtime=True),
    Param('hindsight_frames', -1, 'Robust preset: every match is checked again this many '
          'frames later against the best path then; the share of recent matches it moved by '
          'more than the confidence radius discounts the confidence (a matcher that often '
          "revises itself is trusted less). 0 = off; -1 = the preset's (robust 10, paper 0); "
          'at most s_max - 1.'),
    Param('device', 'cpu', 'cpu | cuda: where the CNN runs (cuda needs a CUDA build of torch).'),
    Param('cnn_threads', 1, 'Threads of the CNN forward pass. 1 (default) leaves the other '
          'cores to the camera driver and DDS, which gave the steadiest latency on 2 cores; '
          '0 = torch default (all cores).'),
    Param('hog_storage', 'int8', 'int8 (fast) | float32 (exact) HOG matching.'),
    Param('search', 'auto', 'exact (every template every frame) | fast (a candidate set per '
          'frame, for large maps: docs/algorithm.md, the map) | auto (fast from 30000 templates '
          'on).'),
    Param('fast_candidates', 256, 'Fast path: templates taken from the coarse indices per '
          'frame (1..100000).'),
    Param('fast_sample', 512, "Fast path: random templates scored every frame for the map's "
          'statistics (1..100000).'),
    Param('fast_beam', 128, 'Fast path: at most this many live templates whose successors '
          'stay in the set (1..100000).'),
    Param('fast_wide_candidates', 1024, 'Fast path, robust preset: templates taken from the '
          "coarse indices while the previous frame's confidence is below 0.5 (a lost robot is "
          'found again through them; 1..100000, at least fast_candidates are taken).'),
    Param('fast_index_cache', 'default', 'Fast path: folder where the index it builds from '
          'the map on configure (coarse indices, int8 rows) is kept, keyed by the map\'s '
          'checksums, and loaded from on the next configure with the same map (about 1-2 s '
          "instead of 17 s at 100 000 templates). 'default' = $XDG_CACHE_HOME/mpf_ros/"
          "fast_index (~/.cache/mpf_ros/fast_index); '' = no cache."),
    Param('check_frame_aspect', True, "Skip (and count as rejected) frames whose aspect ratio "
          "differs from the map's reference frames by more than 5 % (another camera, crop or "
          'rotation); any resolution at the same aspect is fine.'),
    Param('qos_reliability', 'reliable', 'reliable | best_effort, for the image subscription.'),
    Param('qos_depth', 10, 'History depth of the image subscription.'),
    Param('pipeline', False, 'Run extraction and matching as two stages on their own threads: '
          "the next frame's descriptors are extracted while the current one is matched (on a "
          'second core), which raises the frame rate the node keeps up with, not the latency '
          'of a frame (each still waits for its own extraction and matching). Frames stay in '
          'order; at most one extracted frame waits for the matcher.'),
    Param('queue_size', 2, 'Frames waiting for processing; when full the oldest is dropped '
          '(and counted in /diagnostics).'),
    Param('map_frame', 'map', 'frame_id of the published template positions and poses.'),
    Param('publish_pose', True, 'Publish /mpf/pose (geometry_msgs/PoseWithCovarianceStamped) for '
          'each accepted match when the map has x, y positions (and a heading, from build-map '
          '--pose-topic); covariance from the template spacing and the confidence.'),
    Param('initialpose_topic', '', "Also publish the pose there (e.g. '/initialpose' for Nav2 "
          "relocalisation), at most once per initialpose_period seconds; '' = off."),
    Param('initialpose_period', 10.0, 'Seconds between two poses on initialpose_topic.',
          runtime=True),
    Param('publish_debug_image', False, 'Publish /mpf/debug_image (sensor_msgs/Image rgb8): '
          'the query frame beside the matched template, with the match drawn on it.'),
    Param('autostart', False, 'Configure and activate at start-up (no lifecycle manager '
          'needed).'),
)

BY_NAME = {p.name: p for p in PARAMS}


def _on_off(name: str):
    def cast(v) -> bool:
        if isinstance(v, bool):
            return v
        if str(v) not in ('on', 'off'):
            raise ConfigError(f"{name}: expected 'on', 'off', true, false or '' (the preset's), "
                              f"got {v!r}")
        return str(v) == 'on'
    return cast


def _speed_classes(v) -> tuple[float, ...]:
    try:
        return parse_speeds(v)
    except (ValueError, ZeroDivisionError):
        raise ConfigError(f"speed_classes: expected comma-separated numbers or fractions such "
                          f"as '0,1/3,0.5,1,1.5,2,3', got {v!r}") from None


def _free_classes(v) -> tuple[float, ...]:
    try:
        return parse_free_speeds(v)
    except (ValueError, ZeroDivisionError):
        raise ConfigError(f"speed_free_classes: expected 'all' or comma-separated numbers or "
                          f"fractions such as '0,1/2,1,3/2,2,3', got {v!r}") from None


def engine_config(values: Mapping[str, Any]) -> EngineConfig:
    """Parameter values -> the core's ``EngineConfig`` (raises ``ConfigError`` with the reason).
    """
    def given(name, cast):
        v = values[name]
        return None if v == '' or (not isinstance(v, str) and v == -1) else cast(v)
    return engine_config_from_preset(
        str(values['preset']), methods=str(values['methods']), fusion=given('fusion', str),
        s_min=given('s_min', int), s_max=given('s_max', int), q_t=given('q_t', float),
        r_window=given('r_window', int), v_max=given('v_max', int),
        reference_speed=given('reference_speed', float),
        speed_classes=given('speed_classes', _speed_classes),
        speed_free_min=given('speed_free_min', float),
        speed_free_classes=given('speed_free_classes', _free_classes),
        stop_view_cost=given('stop_view_cost', float),
        view_evidence=given('view_evidence', _on_off('view_evidence')),
        move_view_cost=given('move_view_cost', float),
        move_view_span=given('move_view_span', _on_off('move_view_span')),
        stay_view_cost=given('stay_view_cost', float),
        stationary_by_evidence=given('stationary_by_evidence',
                                     _on_off('stationary_by_evidence')),
        accept_threshold=given('accept_threshold', float),
        accept_confidence=given('accept_confidence', float),
        accept_min_evidence=given('accept_min_evidence', float),
        accept_continuity=given('accept_continuity', _on_off('accept_continuity')),
        match_on=given('match_on', str),
        hindsight_frames=given('hindsight_frames', int))


def fast_options(values: Mapping[str, Any]) -> dict:
    """The fast path's sizes (``core.fast.FastEngine`` keywords) from the node parameters."""
    return {'candidates': int(values['fast_candidates']), 'sample': int(values['fast_sample']),
            'beam': int(values['fast_beam']),
            'wide_candidates': int(values['fast_wide_candidates']),
            'cache_dir': fast_cache_dir(values['fast_index_cache'])}


def fast_cache_dir(value: str):
    """The ``fast_index_cache`` parameter as a folder (``None``: no cache)."""
    from pathlib import Path

    from mpf_ros.core.fast_cache import default_dir
    value = str(value)
    if value == '':
        return None
    return default_dir() if value == 'default' else Path(value).expanduser()


def validate(values: Mapping[str, Any]) -> None:
    """Check every parameter; raises ``ConfigError`` naming the bad one."""
    engine_config(values)
    if values['device'] not in ('cpu', 'cuda'):
        raise ConfigError(f"device: expected 'cpu' or 'cuda', got {values['device']!r}")
    if values['search'] not in ('exact', 'fast', 'auto'):
        raise ConfigError(f"search: expected 'exact', 'fast' or 'auto', got "
                          f"{values['search']!r}")
    for key in ('fast_candidates', 'fast_sample', 'fast_beam', 'fast_wide_candidates'):
        if not 1 <= int(values[key]) <= 100000:
            raise ConfigError(f'{key}: expected 1..100000, got {values[key]}')
    cache = fast_cache_dir(values['fast_index_cache'])
    if cache is not None and cache.exists() and not cache.is_dir():
        raise ConfigError(f'fast_index_cache: expected a folder (or \'default\', or \'\' for '
                          f'no cache), got {str(values["fast_index_cache"])!r}, which is a file')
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
    try:
        period = float(values['initialpose_period'])
    except (TypeError, ValueError):
        period = float('nan')
    if not 0.1 <= period <= 3600:
        raise ConfigError(f"initialpose_period: expected 0.1 .. 3600 seconds, got "
                          f"{values['initialpose_period']!r}")
    topic = str(values['initialpose_topic'])
    if topic and (' ' in topic or topic in ('/mpf/pose', str(values['image_topic']))):
        raise ConfigError(f'initialpose_topic: expected a topic name other than /mpf/pose and '
                          f'the image topic, got {topic!r}')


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

"""The node's parameter table (``mpf_ros/ros/params.py``) without ROS: what a user may set, how
a bad value is refused, what the removed parameters say, and that the preset alone sets the
engine. The node's own use of it is in test_ros_node.py."""

from __future__ import annotations

import pytest

from mpf_ros.core.config import engine_config_from_preset, parse_free_speeds, parse_speeds
from mpf_ros.core.errors import ConfigError
from mpf_ros.ros.params import (BY_NAME, PARAMS, REMOVED, compressed, engine_config, removed_in,
                                validate, yaml_text)


def defaults() -> dict:
    return {p.name: p.default for p in PARAMS}


def test_a_user_sets_at_most_fifteen_parameters_each_defined_once():
    assert len(PARAMS) <= 15
    assert len(BY_NAME) == len(PARAMS)
    assert not set(BY_NAME) & set(REMOVED)
    assert BY_NAME['preset'].default == 'robust'
    validate(defaults())


@pytest.mark.parametrize('name,value,message', [
    ('preset', 'robust-window', 'preset: expected one of robust, paper'),
    ('device', 'gpu', "device: expected one of cpu, cuda, got 'gpu'"),
    ('search', 'fastest', 'search: expected one of exact, fast, auto'),
    ('qos_reliability', 'sometimes', 'qos_reliability: expected one of'),
    ('queue_size', 0, 'queue_size: expected 1 .. 1000, got 0'),
    ('cnn_threads', -1, 'cnn_threads: expected 0 .. 256'),
    ('queue_size', 'ten', "queue_size: expected an integer, got 'ten'"),
    ('queue_size', True, 'queue_size: expected an integer, got True'),
    ('pipeline', 'yes', "pipeline: expected a bool, got 'yes'"),
    ('image_topic', '', 'image_topic: expected a topic name'),
    ('initialpose_topic', '/mpf/pose', 'initialpose_topic: expected a topic name other'),
])
def test_a_bad_value_is_refused_naming_the_parameter(name, value, message):
    values = defaults()
    values[name] = value
    with pytest.raises(ConfigError, match=message):
        validate(values)


def test_removed_parameters_name_their_replacement():
    lines = removed_in(['s_min', 'compressed', 'qos_depth', 'map_path', 'nonsense'])
    assert len(lines) == 3  # map_path is a parameter, nonsense was never one
    text = '\n'.join(lines)
    assert "'s_min' was removed: fixed by the preset" in text
    assert "'compressed' was removed: image_topic" in text
    assert "'qos_depth' was removed: queue_size" in text
    # every parameter of the previous release that is not in the table is in REMOVED
    previous = {'map_path', 'image_topic', 'compressed', 'preset', 'methods', 'fusion', 's_min',
                's_max', 'q_t', 'r_window', 'v_max', 'reference_speed', 'speed_classes',
                'speed_free_min', 'speed_free_classes', 'stop_view_cost', 'view_evidence',
                'move_view_cost', 'move_view_span', 'stay_view_cost', 'stationary_by_evidence',
                'accept_threshold', 'accept_confidence', 'accept_min_evidence', 'match_on',
                'accept_continuity', 'hindsight_frames', 'device', 'cnn_threads',
                'hog_storage', 'search', 'fast_candidates', 'fast_sample', 'fast_beam',
                'fast_wide_candidates', 'fast_index_cache', 'check_frame_aspect',
                'qos_reliability', 'qos_depth', 'pipeline', 'queue_size', 'map_frame',
                'publish_pose', 'initialpose_topic', 'initialpose_period',
                'publish_debug_image', 'autostart'}
    assert len(previous) == 47
    assert previous - set(BY_NAME) == set(REMOVED)


@pytest.mark.parametrize('preset', ['robust', 'paper'])
def test_the_preset_alone_sets_the_engine(preset):
    values = dict(defaults(), preset=preset)
    methods = ('sad', 'hog', 'cnn', 'cnnd')
    assert engine_config(values, methods) == engine_config_from_preset(preset)
    assert engine_config(values, ('sad', 'hog')).methods == ('sad', 'hog')


@pytest.mark.parametrize('topic,want', [('/camera/image_raw', False),
                                        ('/camera/image_raw/compressed', True),
                                        ('/camera/compressed/', True),
                                        ('/camera/image_compressed', False)])
def test_a_topic_ending_in_compressed_carries_compressed_images(topic, want):
    assert compressed(dict(defaults(), image_topic=topic)) is want


def test_the_shipped_parameter_file_is_the_table():
    from pathlib import Path
    shipped = (Path(__file__).resolve().parents[1] / 'config' / 'localizer.yaml').read_text()
    assert shipped == yaml_text(), 'regenerate config/localizer.yaml from mpf_ros.ros.params'


def test_speed_lists_of_evaluate_flags_read_fractions():
    assert parse_speeds('0,1/3,1,2') == (0.0, 1 / 3, 1.0, 2.0)
    assert parse_free_speeds('all') == ()
    assert parse_free_speeds('0, 1/2') == (0.0, 0.5)
    with pytest.raises(ValueError):
        parse_speeds('0,1,fast')

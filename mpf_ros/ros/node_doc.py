"""docs/node.md, generated: the localizer node's topics, the fields of mpf_ros_msgs/Match and
every parameter, from the definitions the node itself uses (``params.PARAMS``, the message
file). ``python -m mpf_ros.ros.node_doc > docs/node.md``; test/test_launch.py fails when the
file and this output differ.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from mpf_ros.ros.params import INITIALPOSE_PERIOD, PARAMS, REMOVED, RESET_TOPIC

MSG = Path(__file__).resolve().parents[2] / 'msg_defs' / 'msg' / 'Match.msg'

#: (topic, type, direction, when, what): the node's interface besides its parameters
TOPICS = (
    ('image_topic (parameter)', 'sensor_msgs/Image, or sensor_msgs/CompressedImage when the '
     'name ends in /compressed', 'subscribed', 'active', 'the camera'),
    ('/mpf/match', 'mpf_ros_msgs/Match', 'published', 'one per processed frame',
     'the match, its confidence and whether to trust it (fields below)'),
    ('/mpf/pose', 'geometry_msgs/PoseWithCovarianceStamped', 'published',
     'accepted matches of a map with poses', 'the matched template\'s pose, with a covariance '
     'from the match\'s interval: for robot_localization or Nav2'),
    ('/mpf/position', 'geometry_msgs/PointStamped', 'published',
     'accepted matches of a map with x, y', 'the matched template\'s position'),
    ('/mpf/fix', 'sensor_msgs/NavSatFix', 'published', 'accepted matches of a lat/lon map',
     'the matched template\'s latitude and longitude'),
    ('/mpf/debug_image', 'sensor_msgs/Image (rgb8)', 'published',
     'with `publish_debug_image: true`', 'the query beside the matched template, with the '
     'verdict'),
    ('initialpose_topic (parameter)', 'geometry_msgs/PoseWithCovarianceStamped', 'published',
     f'when set, at most every {INITIALPOSE_PERIOD:g} s',
     'the pose again, e.g. on /initialpose for Nav2'),
    (RESET_TOPIC, 'std_msgs/Empty', 'subscribed', 'active',
     'reset the belief (a kidnap the robot knows of, a restart mid-route): the next frame '
     'starts a new sequence, as on activation (`ros2 topic pub --once /mpf/reset '
     'std_msgs/msg/Empty {}`)'),
    ('/diagnostics', 'diagnostic_msgs/DiagnosticArray', 'published', '1 Hz',
     'frame counters (received, processed, dropped, rejected, lost, accepted), timings, '
     'the newest revision_rate'),
)


def message_fields(text: str) -> list[tuple[str, str, str]]:
    """``(type, name, comment)`` of each field of a .msg text; the comment is the block of
    ``#`` lines right above the field (fields in a row without one between share it)."""
    fields, comment, after_field = [], [], False
    for line in text.splitlines():
        s = line.strip()
        if not s:
            comment, after_field = [], False
        elif s.startswith('#'):
            if after_field:
                comment, after_field = [], False
            comment.append(s.lstrip('#').strip())
        else:
            m = re.match(r'(\S+)\s+(\w+)', s)
            if m:
                fields.append((m.group(1), m.group(2), ' '.join(comment)))
            after_field = True
    return fields


def _type(v) -> str:
    return {bool: 'bool', int: 'integer', float: 'double', str: 'string'}[type(v)]


def _cell(text: str) -> str:
    return str(text).replace('|', '\\|').replace('\n', ' ')


FAULTS = Path(__file__).resolve().parents[2] / 'results' / 'faults' / 'faults.json'


def fault_section() -> list[str]:
    """What the node does when the robot leaves the map, from the fault suite's record
    (``python -m experiments.fault_suite``; nothing where the record is not there)."""
    import json
    if not FAULTS.is_file():
        return []
    d = json.loads(FAULTS.read_text())
    rows = d['rows']
    out = ['', '## Faults: off the route, holes, kidnaps, laps, occlusions', '',
           'A map is a list of segments (docs/map_format.md): the engine never steps from '
           'the end of one into the start of the next. Where the robot is at none of the '
           "map's places (a detour, a stretch the map lacks, past its end), an off-route "
           'hypothesis outside the map takes the posterior\'s mass: `status` is '
           '`off_route`, the confidence of every place falls and nothing is accepted. A '
           'kidnap, a restart or a long occlusion is a jump like any other; '
           f'`{RESET_TOPIC}` starts the belief again at once when the robot knows it was '
           'moved. Measured on faults built from the development data (in-sample: the '
           'off-route level was chosen on these runs, leave-one-dataset-out in '
           'docs/results.md), robust preset, both directions of the three pairs '
           f"(`{d['command']}`, commit {d['commit'][:10]}, {d['machine']}):", '',
           '| case | runs | accepted off the route | lowest precision of accepted (runs '
           'with 20+ accepted) | frames to the first right acceptance after the fault, '
           'median / worst | the same stretch from a cold start, median |',
           '|---|---|---|---|---|---|']
    names = []
    for r in rows:
        base = r['case'].rsplit('-', 1)[0] if r['case'].startswith('occlusion') else r['case']
        if base not in names:
            names.append(base)
    for name in names:
        mine = [r for r in rows if (r['case'].startswith('occlusion') and name == 'occlusion')
                or r['case'] == name]
        prec = [r['precision_accepted'] for r in mine if r['precision_accepted'] is not None
                and r['n_accepted'] >= 20]
        rec = sorted(r['to_right_accept'] for r in mine if r.get('to_right_accept') is not None)
        never = sum(1 for r in mine if 'fault_end' in r and r.get('to_right_accept') is None)
        cold = sorted(r['cold_to_right_accept'] for r in mine
                      if r.get('cold_to_right_accept') is not None)
        after = '' if not rec and not never else \
            f"{rec[len(rec) // 2] if rec else '-'} / {rec[-1] if rec else '-'}" + \
            (f' ({never} never within the run)' if never else '')
        label = 'occlusion, 1 to 30 frames' if name == 'occlusion' else name
        out.append(f"| {label} | {len(mine)} | {sum(r['accepted_off_route'] for r in mine)} | "
                   f"{min(prec):.3f} | " if prec else
                   f"| {label} | {len(mine)} | {sum(r['accepted_off_route'] for r in mine)} "
                   f"| - | ")
        out[-1] += f"{after} | {cold[len(cold) // 2] if cold else ''} |"
    return out


def markdown() -> str:
    out = ['# The localizer node', '',
           'Generated by `python -m mpf_ros.ros.node_doc` from the node\'s own definitions '
           '(`mpf_ros/ros/params.py`, `msg_defs/msg/Match.msg`); do not edit by hand.', '',
           '`ros2 run mpf_ros localizer --ros-args --params-file FILE` or '
           '`ros2 launch mpf_ros localizer.launch.py map_path:=MAP.npz`. A lifecycle node: '
           'configure loads and checks the map and the models (on failure it logs why and '
           'stays unconfigured), activate subscribes and publishes, deactivate stops, cleanup '
           'releases the map.', '', '## Topics', '',
           '| topic | type | | when | what |', '|---|---|---|---|---|']
    out += [f'| `{t}` | {ty} | {d} | {w} | {_cell(x)} |' for t, ty, d, w, x in TOPICS]
    out += ['', '## mpf_ros_msgs/Match', '', '| field | type | meaning |', '|---|---|---|']
    out += [f'| `{n}` | `{t}` | {_cell(c)} |' for t, n, c in message_fields(MSG.read_text())]
    out += ['', '## Parameters', '',
            'Every parameter the node reads, with its type, default and allowed values '
            '(`config/localizer.yaml` holds the same defaults). All are read on configure; '
            'while the node is configured or active a change is refused with the reason. '
            'Everything else the engine does is fixed by the preset.', '',
            '| parameter | type | default | allowed | meaning |', '|---|---|---|---|---|']
    for p in PARAMS:
        default = repr(p.default) if isinstance(p.default, str) else str(p.default).lower() \
            if isinstance(p.default, bool) else str(p.default)
        allowed = ', '.join(f'`{c}`' for c in p.choices) if p.choices else \
            f'{p.range[0]} .. {p.range[1]}' if p.range else ''
        out.append(f'| `{p.name}` | {p.type_name} | `{default}` | {allowed} | '
                   f'{_cell(p.description)} |')
    out += ['', '## Removed parameters', '',
            'A parameter file that sets one of these fails configure with the message beside '
            'it (the node does not ignore it).', '', '| parameter | instead |', '|---|---|']
    out += [f'| `{name}` | {_cell(why)} |' for name, why in sorted(REMOVED.items())]
    out += fault_section()
    return '\n'.join(out) + '\n'


if __name__ == '__main__':
    sys.stdout.write(markdown())

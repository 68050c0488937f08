"""launch/localizer.launch.py without the launch packages (not on these machines): it compiles,
declares the documented arguments, sets only parameters the node declares, and is installed."""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

from mpf_ros.ros.params import BY_NAME

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / 'launch' / 'localizer.launch.py'


def _tree():
    return ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))


def test_launch_file_compiles_and_declares_the_documented_arguments():
    compile(LAUNCH.read_text(), str(LAUNCH), 'exec')
    declared = [c.args[0].value for c in ast.walk(_tree()) if isinstance(c, ast.Call)
                and getattr(c.func, 'id', '') == 'DeclareLaunchArgument']
    assert declared == ['map_path', 'image_topic', 'params_file', 'autostart']
    # params_file defaults to <share of mpf_ros>/config/localizer.yaml
    joins = [c for c in ast.walk(_tree()) if isinstance(c, ast.Call)
             and getattr(c.func, 'id', '') == 'PathJoinSubstitution']
    assert len(joins) == 1
    parts = joins[0].args[0].elts
    assert isinstance(parts[0], ast.Call) and parts[0].func.id == 'FindPackageShare' and \
        parts[0].args[0].value == 'mpf_ros'
    assert [p.value for p in parts[1:]] == ['config', 'localizer.yaml']
    params = [c for c in ast.walk(_tree()) if isinstance(c, ast.Call)
              and getattr(c.func, 'id', '') == 'DeclareLaunchArgument'
              and c.args[0].value == 'params_file']
    default = {k.arg: k.value for k in params[0].keywords}['default_value']
    assert isinstance(default, ast.Name) and default.id == 'default_params'


def test_every_parameter_the_launch_file_sets_is_declared_by_the_node():
    keys = [k.value for d in ast.walk(_tree()) if isinstance(d, ast.Dict) for k in d.keys
            if isinstance(k, ast.Constant)]
    assert keys == ['map_path', 'image_topic', 'autostart']
    assert all(k in BY_NAME for k in keys)
    node = next(c for c in ast.walk(_tree()) if isinstance(c, ast.Call)
                and getattr(c.func, 'id', '') == 'Node')
    kw = {k.arg: k.value.value for k in node.keywords if isinstance(k.value, ast.Constant)}
    assert kw['package'] == 'mpf_ros' and kw['executable'] == 'localizer'
    # the name the parameter file is keyed by (config/localizer.yaml: "mpf_localizer:")
    assert kw['name'] == 'mpf_localizer'
    assert (ROOT / 'config' / 'localizer.yaml').read_text().startswith('mpf_localizer:\n')


def test_the_install_places_the_launch_file():
    setup = (ROOT / 'setup.py').read_text()
    assert "('share/' + package_name + '/launch', ['launch/localizer.launch.py'])" in setup
    installed = Path(sys.prefix) / 'share' / 'mpf_ros' / 'launch' / 'localizer.launch.py'
    if not (Path(sys.prefix) / 'share' / 'mpf_ros').is_dir():
        pytest.skip('mpf_ros is not installed into this Python (scripts/setup_venv.sh)')
    assert installed.read_text() == LAUNCH.read_text()


def test_docs_node_md_is_generated_from_the_nodes_definitions():
    """docs/node.md is `python -m mpf_ros.ros.node_doc`'s output: a parameter, a message field
    or a topic changed without regenerating it fails here."""
    from mpf_ros.ros import node_doc
    doc = (ROOT / 'docs' / 'node.md').read_text()
    assert doc == node_doc.markdown(), 'regenerate: python -m mpf_ros.ros.node_doc > docs/node.md'
    from mpf_ros.ros.params import PARAMS
    assert all(f'| `{p.name}` |' in doc for p in PARAMS)
    # every topic the node creates is in the table, and every table topic is in the node
    node = (ROOT / 'mpf_ros' / 'ros' / 'localizer_node.py').read_text()
    created = set(re.findall(r"'(/mpf/\w+|/diagnostics)'", node))
    from mpf_ros.ros.params import RESET_TOPIC
    if 'RESET_TOPIC' in node:  # the reset subscription's name lives with the parameters
        created.add(RESET_TOPIC)
    listed = {t for t, *_ in node_doc.TOPICS if t.startswith('/')}
    assert created == listed


def test_message_fields_are_read_with_their_comments():
    from mpf_ros.ros.node_doc import message_fields
    assert message_fields('# a\nint32 x\nint32 y\n\n# b\n# c\nbool z\n') == [
        ('int32', 'x', 'a'), ('int32', 'y', 'a'), ('bool', 'z', 'b c')]

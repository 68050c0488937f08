"""The test suite's own rules: every subprocess a test starts has a timeout (a hung child
fails its test instead of stalling CI until its 90 minutes run out)."""

from __future__ import annotations

import ast
from pathlib import Path

HERE = Path(__file__).resolve().parent
BLOCKING = ('run', 'call', 'check_call', 'check_output')


def calls_without_timeout(source: str) -> list[int]:
    """Lines of the blocking ``subprocess`` calls in ``source`` that give no ``timeout``."""
    return [node.lineno for node in ast.walk(ast.parse(source))
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
            and isinstance(node.func.value, ast.Name) and node.func.value.id == 'subprocess'
            and node.func.attr in BLOCKING
            and not any(k.arg == 'timeout' for k in node.keywords)]


def test_the_rule_tells_a_call_with_a_timeout_from_one_without():
    assert calls_without_timeout('import subprocess\nsubprocess.run(["true"])\n'
                                 'subprocess.run(["true"], timeout=5)\n') == [2]


def test_every_blocking_subprocess_call_in_the_tests_has_a_timeout():
    missing = [f'{path.name}:{line}' for path in sorted(HERE.glob('*.py'))
               for line in calls_without_timeout(path.read_text())]
    assert not missing, missing


PACKAGE = HERE.parent / 'mpf_ros'


def package_imports(root: Path = PACKAGE) -> dict[str, set[str]]:
    """Module -> the package's modules it imports, anywhere in it (a lazy import inside a
    function ties two files as firmly as one at the top)."""
    modules = {'.'.join(p.relative_to(root.parent).with_suffix('').parts).removesuffix(
        '.__init__'): p for p in root.rglob('*.py')}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f'{node.module}.{a.name}' for a in node.names] + [node.module]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            hits = [t for t in targets[:-1] if t in modules] if isinstance(
                node, ast.ImportFrom) else []  # 'from pkg import module, ...'
            for t in hits or targets:
                if t in modules and t != name and modules[t].name != '__init__.py':
                    deps.add(t)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_circle_finder_finds_a_circle_and_only_one():
    assert cycles({'a': {'b'}, 'b': {'c'}, 'c': {'a'}, 'd': {'a'}}) == [['a', 'b', 'c']]
    assert cycles({'a': {'b'}, 'b': set()}) == []


def test_no_two_modules_of_the_package_import_each_other_in_a_circle():
    graph = package_imports()
    assert 'mpf_ros.core.sequence.hmm' in graph['mpf_ros.core.sequence.engine']
    assert cycles(graph) == []


#: "No source file over about 600 lines": the longest today is 617 (the node).
MAX_LINES = 650


def test_no_source_file_is_over_about_600_lines():
    root = Path(__file__).resolve().parents[1]
    files = sorted((root / 'mpf_ros').rglob('*.py')) + sorted((root / 'experiments').glob('*.py'))
    assert len(files) > 50
    long = {str(f.relative_to(root)): n for f in files
            if (n := len(f.read_text().splitlines())) > MAX_LINES}
    assert long == {}


ROS_MODULES = ('rclpy', 'rosbags', 'sensor_msgs', 'geometry_msgs', 'std_msgs', 'mpf_ros_msgs',
               'builtin_interfaces', 'launch', 'ament_index_python', 'mpf_ros.ros', 'mpf_ros.bags')


def test_the_core_imports_no_ros():
    core = sorted((PACKAGE / 'core').rglob('*.py'))
    assert len(core) > 20
    found = {}
    for path in core:
        for node in ast.walk(ast.parse(path.read_text())):
            names = [node.module or ''] if isinstance(node, ast.ImportFrom) else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            bad = [n for n in names if n.split('.')[0] in ROS_MODULES or n.startswith(
                ('mpf_ros.ros', 'mpf_ros.bags'))]
            if bad:
                found.setdefault(path.name, []).extend(bad)
    assert found == {}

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

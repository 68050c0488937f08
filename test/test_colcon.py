"""The README's colcon recipe, run: both packages built by colcon in a fresh workspace over the
venv's ROS prefix, imported from it, and the workspace's localizer started (needs colcon:
Debian's `apt-get install colcon`, which .ci/run does when it can)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(shutil.which('colcon') is None, reason='colcon is not installed '
                    '(apt-get install colcon)')
def test_colcon_builds_both_packages_and_the_node_runs_from_the_workspace():
    if not (ROOT / '.venv' / 'bin' / 'python').exists():
        pytest.skip('no .venv (scripts/setup_venv.sh)')
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    out = subprocess.run(['bash', str(ROOT / 'scripts' / 'colcon_build.sh')], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert 'Summary: 2 packages finished' in out.stdout + out.stderr
    assert 'colcon workspace ok' in out.stdout and 'colcon build ok' in out.stdout

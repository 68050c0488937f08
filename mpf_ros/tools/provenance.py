"""Where a result file came from: the command, the commit (and whether the tree had local
changes), the date and the machine. ``bench --json`` and the experiments write it into their
JSON."""
from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _git(*args: str) -> str:
    try:
        return subprocess.run(['git', *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=30).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return ''


def machine() -> str:
    """Host name, CPU model, core count and Python."""
    cpu = ''
    try:
        with open('/proc/cpuinfo') as f:
            cpu = next(line.split(':', 1)[1].strip() for line in f
                       if line.startswith('model name'))
    except (OSError, StopIteration):
        pass
    return (f'{platform.node()}: {cpu}, {os.cpu_count()} cores, '
            f'{platform.python_implementation()} {platform.python_version()}')


def provenance(command: str) -> dict:
    return {'command': command, 'commit': _git('rev-parse', 'HEAD'),
            'dirty': bool(_git('status', '--porcelain')),
            'date': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime()), 'machine': machine()}

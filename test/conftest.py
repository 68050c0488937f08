"""Shared fixtures: the built-in demo route extracted once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'


def dataset_frames(per_folder: int):
    """``(path, rgb)`` of ``per_folder`` frames spread over every development traverse
    (skips the test where ../shared/data is not beside the clone)."""
    import pytest
    from mpf_ros.core.describe.imageops import load_rgb
    if not DATA.is_dir():
        pytest.skip('../shared/data is not here')
    folders = sorted(p for p in DATA.glob('*/*') if p.is_dir())
    assert len(folders) >= 6, f'expected the development traverses under {DATA}'
    for folder in folders:
        files = sorted(folder.glob('*.png')) + sorted(folder.glob('*.jpg'))
        for f in files[::max(1, len(files) // per_folder)][:per_folder]:
            yield f, load_rgb(f)

#: With MPF_FAIL_ON_SKIP=1 (.ci/run sets it) a skipped test fails the run unless its reason
#: matches one of these, or one of MPF_ALLOWED_SKIPS (comma separated; .ci/run adds
#: 'colcon' only when it could not install colcon and 'shared/data' only when ../shared/data
#: is not beside the clone, and says so). A ROS or tool skip in CI means a broken install,
#: not a test to leave out.
ALLOWED_SKIPS = ('GPU', 'CUDA')
_skipped: list[tuple[str, str]] = []


def _skip_reason(report) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2])
    return str(longrepr)


def pytest_runtest_logreport(report):
    if report.skipped and not hasattr(report, 'wasxfail'):
        _skipped.append((report.nodeid, _skip_reason(report)))


def pytest_collectreport(report):
    if report.skipped:
        _skipped.append((report.nodeid, _skip_reason(report)))


def pytest_sessionfinish(session, exitstatus):
    if os.environ.get('MPF_FAIL_ON_SKIP') != '1':
        return
    allowed = ALLOWED_SKIPS + tuple(
        a.strip() for a in os.environ.get('MPF_ALLOWED_SKIPS', '').split(',') if a.strip())
    unexpected = [(n, r) for n, r in _skipped if not any(a in r for a in allowed)]
    if unexpected:
        lines = '\n'.join(f'  {n}: {r}' for n, r in unexpected)
        print(f'\nMPF_FAIL_ON_SKIP: {len(unexpected)} unexpected skip(s) (allowed: '
              f'{", ".join(allowed)}):\n{lines}')
        session.exitstatus = 1


@pytest.fixture(scope='session')
def demo_route():
    from mpf_ros.core.eval.demo_route import make_demo_route
    return make_demo_route()


@pytest.fixture(scope='session')
def extractor():
    from mpf_ros.core.config import ExtractorConfig
    from mpf_ros.core.describe.extractor import FeatureExtractor
    return FeatureExtractor(ExtractorConfig())


@pytest.fixture(scope='session')
def demo_stores(demo_route, extractor):
    from mpf_ros.core.map.build import build_store
    ref = build_store(demo_route.reference, extractor,
                      [f'r{i}' for i in range(len(demo_route.reference))])
    query = build_store(demo_route.query, extractor,
                        [f'q{i}' for i in range(len(demo_route.query))])
    return ref, query

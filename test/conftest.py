"""Shared fixtures: the built-in demo route extracted once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'


@pytest.fixture(scope='session')
def demo_route():
    from mpf_ros.core.demo_route import make_demo_route
    return make_demo_route()


@pytest.fixture(scope='session')
def extractor():
    from mpf_ros.core.config import ExtractorConfig
    from mpf_ros.core.extractor import FeatureExtractor
    return FeatureExtractor(ExtractorConfig())


@pytest.fixture(scope='session')
def demo_stores(demo_route, extractor):
    from mpf_ros.core.store import build_store
    ref = build_store(demo_route.reference, extractor,
                      [f'r{i}' for i in range(len(demo_route.reference))])
    query = build_store(demo_route.query, extractor,
                        [f'q{i}' for i in range(len(demo_route.query))])
    return ref, query

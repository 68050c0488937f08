"""Map builds on a Dask distributed cluster: ``build-map ... --cluster ADDRESS|local:N``.

The driver (the ``build-map`` process) reads the traverse as it always does (poses,
keyframes, the bag streamed one image at a time), sends batches of frames to the workers,
which extract the descriptors with the same ``FeatureExtractor`` code, and gets them back in
order, so the map is the single-process map byte for byte (with ``SOURCE_DATE_EPOCH`` set;
otherwise only its creation time differs). The workers need mpf_ros and its dependencies
installed (the same versions: the network's identity and weights checksum are checked), not
the data: the frames travel with the tasks.

``local:N`` starts a local cluster of N single-threaded worker processes; any other value is
the address of a running scheduler (``tcp://host:8786``).
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
from typing import Iterable, Iterator

import numpy as np

from mpf_ros.core.config import ExtractorConfig
from mpf_ros.core.errors import ConfigError
from mpf_ros.core.describe.extractor import Descriptors, FeatureExtractor

log = logging.getLogger('mpf_ros')

_WORKER_EXTRACTORS: dict[str, FeatureExtractor] = {}


def parse_cluster(spec: str) -> tuple[str, int | str]:
    """``'local:N'`` -> ``('local', N)``; an address -> ``('address', spec)``."""
    spec = str(spec).strip()
    if spec.startswith('local:'):
        try:
            n = int(spec[6:])
        except ValueError:
            n = 0
        if not 1 <= n <= 256:
            raise ConfigError(f"--cluster: expected 'local:N' with N workers in 1..256, got "
                              f'{spec!r}')
        return 'local', n
    if not spec or ' ' in spec:
        raise ConfigError(f"--cluster: expected a scheduler address (tcp://host:8786) or "
                          f"'local:N', got {spec!r}")
    return 'address', spec


@contextlib.contextmanager
def connect(spec: str):
    """A ``distributed.Client`` for ``spec``; a local cluster is shut down on exit."""
    kind, value = parse_cluster(spec)
    logging.getLogger('distributed').setLevel(logging.WARNING)  # its INFO lines are noise here
    try:
        from distributed import Client, LocalCluster
    except ImportError as err:  # pragma: no cover - pinned in requirements.txt
        raise ConfigError('--cluster needs the packages dask and distributed') from err
    if kind == 'local':
        cluster = LocalCluster(n_workers=int(value), threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.WARNING)
        client = Client(cluster)
    else:
        cluster = None
        try:
            client = Client(str(value), timeout='30s')
        except OSError as err:
            raise ConfigError(f'--cluster {value}: cannot reach the scheduler ({err})') from err
    try:
        n = len(client.scheduler_info().get('workers', {}))
        log.info('cluster %s: %d worker(s)', spec, n)
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _worker_extractor(config: str) -> FeatureExtractor:
    """The extractor of this worker process for ``config`` (JSON), built once."""
    ex = _WORKER_EXTRACTORS.get(config)
    if ex is None:
        ex = FeatureExtractor(ExtractorConfig.from_dict(json.loads(config)))
        _WORKER_EXTRACTORS[config] = ex
    return ex


def _extract_batch(config: str, frames: list[np.ndarray]) -> list[Descriptors]:
    """Runs on a worker: the descriptors of ``frames``."""
    ex = _worker_extractor(config)
    return [ex.extract(f) for f in frames]


class ClusterExtractor:
    """A ``FeatureExtractor`` whose ``extract_stream`` runs on the cluster's workers.

    ``batch`` frames go in one task; at most ``2 x workers`` tasks are in flight, so the driver
    never holds more than that many batches of frames and descriptors."""

    def __init__(self, local: FeatureExtractor, client, batch: int = 8) -> None:
        if batch < 1:
            raise ConfigError(f'cluster batch: expected >= 1 frames, got {batch}')
        self._local, self._client, self.batch = local, client, batch
        self.config = local.config
        self._key = json.dumps(local.config.to_dict(), sort_keys=True)
        workers = client.scheduler_info().get('workers', {})
        self._in_flight = max(2, 2 * len(workers))
        identities = client.run(_identity, self._key)
        mine = local.network_identity()
        for address, theirs in identities.items():
            if theirs != mine:
                raise ConfigError(f'worker {address} extracts with another network: '
                                  f'{theirs} vs {mine} here; install the same mpf_ros and '
                                  'model on every worker')

    def network_identity(self):
        return self._local.network_identity()

    def extract(self, rgb: np.ndarray) -> Descriptors:
        return self._local.extract(rgb)

    def extract_stream(self, frames: Iterable[np.ndarray]
                       ) -> Iterator[tuple[np.ndarray, Descriptors]]:
        pending: collections.deque = collections.deque()

        def submit(batch):
            pending.append((batch, self._client.submit(_extract_batch, self._key, batch,
                                                       pure=False)))

        def drain(keep: int):
            while len(pending) > keep:
                batch, future = pending.popleft()
                yield from zip(batch, future.result())

        batch: list[np.ndarray] = []
        for rgb in frames:
            batch.append(np.asarray(rgb))
            if len(batch) == self.batch:
                submit(batch)
                batch = []
                yield from drain(self._in_flight)
        if batch:
            submit(batch)
        yield from drain(0)


def _identity(config: str) -> dict:
    return _worker_extractor(config).network_identity()

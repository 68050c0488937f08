"""A cache of the fast path's index per map: what ``FastEngine`` derives from a map before its
first frame (the coarse indices' principal components and int8 rankings, the int8 rows of HOG
and the CNN with their scales), so that a node configured again on the same map does not pass
over the whole map again (about 17 s at N = 100 000 on the development VM, minutes at 10^6).

An entry is a folder of ``.npy`` files and a ``manifest.json`` (each file's SHA-256), named by
a key over the map's content (the SHA-256 of its members, as the map file records and
``TemplateStore.load`` verifies them), the methods, the coarse index's size, the format
version of this cache and the NumPy and torch versions (the fit is deterministic for a given
pair). A map changed in any byte has another key. An entry is written to a temporary folder
and renamed into place (a reader never sees half of one); an entry that fails its checksums,
is truncated or unreadable is ignored, the index is built again and the entry rewritten. A
folder that cannot be written (read-only, full) only costs the build: the engine works the same.
A folder keeps the ``KEEP_ENTRIES`` most recently used entries (each about its map's size).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from mpf_ros.core.map.store import _sha

#: Bump when what ``FastEngine`` derives from a map changes.
CACHE_VERSION = 2
#: Entries kept in a folder (the most recently used): an entry is about the size of its map,
#: and a robot whose map is rebuilt now and then should not fill its disk with old ones.
KEEP_ENTRIES = 3
#: A half-written entry (a ``.key.*`` folder) older than this was left by a process that died.
STALE_TMP_S = 3600.0


def default_dir() -> Path:
    """``$XDG_CACHE_HOME/mpf_ros/fast_index`` (``~/.cache/mpf_ros/fast_index``)."""
    base = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(base) / 'mpf_ros' / 'fast_index'


def cache_key(store, methods, coarse_dims: int, extra: dict | None = None) -> str | None:
    """The entry's name for ``store`` and these sizes; ``None`` for a map with no content id
    (built in memory, not loaded from a file)."""
    content = getattr(store, 'content_id', '')
    if not content:
        return None
    import torch
    parts = {'version': CACHE_VERSION, 'map': content, 'n': int(store.n_templates),
             'methods': list(methods), 'coarse_dims': int(coarse_dims),
             'numpy': np.__version__, 'torch': torch.__version__, **(extra or {})}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:40]


def load(folder: Path, key: str) -> tuple[dict[str, np.ndarray] | None, str]:
    """``(arrays, why)``: the entry's arrays, or ``None`` and why there is none (missing,
    corrupted, unreadable)."""
    entry = Path(folder) / key
    if not entry.is_dir():
        return None, 'no entry'
    try:
        manifest = json.loads((entry / 'manifest.json').read_text())
        if manifest.get('version') != CACHE_VERSION:
            return None, f'entry of version {manifest.get("version")!r}'
        out = {}
        for name, sha in manifest['arrays'].items():
            a = np.load(entry / f'{name}.npy', allow_pickle=False)
            if _sha(a) != sha:
                return None, f'{name} fails its checksum'
            out[name] = a
        try:
            os.utime(entry / 'manifest.json')  # used now: kept by ``prune``
        except OSError:
            pass
        return out, ''
    except Exception as err:  # noqa: BLE001 - any unreadable entry means: build again
        return None, f'unreadable ({type(err).__name__}: {err})'


def save(folder: Path, key: str, arrays: dict[str, np.ndarray]) -> tuple[bool, str]:
    """Write the entry atomically; ``(written, why not)``. Never raises for I/O errors."""
    folder = Path(folder)
    tmp = None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f'.{key}.', dir=folder))
        manifest = {'version': CACHE_VERSION, 'arrays': {}}
        for name, a in arrays.items():
            a = np.ascontiguousarray(a)
            np.save(tmp / f'{name}.npy', a, allow_pickle=False)
            manifest['arrays'][name] = _sha(a)
        (tmp / 'manifest.json').write_text(json.dumps(manifest))
        entry = folder / key
        if entry.exists():  # a damaged entry (load refused it): replaced
            shutil.rmtree(entry, ignore_errors=True)
        os.rename(tmp, entry)
        prune(folder, keep_key=key)
        return True, ''
    except OSError as err:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        return False, f'{type(err).__name__}: {err}'


def prune(folder: Path, keep: int = KEEP_ENTRIES, keep_key: str | None = None) -> list[str]:
    """Remove all but the ``keep`` most recently used entries (never ``keep_key``) and
    half-written ones older than ``STALE_TMP_S``; returns the names removed."""
    import time
    folder = Path(folder)
    removed = []
    try:
        items = list(folder.iterdir())
    except OSError:
        return removed
    entries = []
    for p in items:
        try:
            if p.name.startswith('.'):
                if p.is_dir() and time.time() - p.stat().st_mtime > STALE_TMP_S:
                    shutil.rmtree(p, ignore_errors=True)
                    removed.append(p.name)
            elif p.is_dir() and (p / 'manifest.json').is_file():
                entries.append(((p / 'manifest.json').stat().st_mtime, p))
        except OSError:
            continue
    entries.sort(reverse=True)
    kept = 0
    for _, p in entries:
        if p.name == keep_key or kept < keep:
            kept += 1
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p.name)
    return removed


def entry_bytes(folder: Path, key: str) -> int:
    entry = Path(folder) / key
    return sum(f.stat().st_size for f in entry.iterdir()) if entry.is_dir() else 0

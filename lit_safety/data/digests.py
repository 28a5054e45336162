"""Content digests of a dataset's images, cached by size and modification time.

The dataset hash that keys every embedding store must change when an image changes, even in
place at the same size. Hashing 342k DeepAccident JPEGs on every read would cost minutes, so each
image's digest is kept in ``<root>/.image_digests.json`` beside its size and mtime, and only new
or touched files are read again. An edit that keeps both the size and the mtime is seen only by
``verify_digests`` (``lit-safety data --verify``), which reads every image again.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

CACHE = ".image_digests.json"


def _read_cache(path: Path) -> dict:
    try:
        return json.loads(path.read_text()) if path.exists() else {}
    except (OSError, json.JSONDecodeError):
        return {}  # a damaged cache is rebuilt, never trusted


def _write_cache(path: Path, cache: dict) -> None:
    try:
        tmp = path.with_name(f"{CACHE}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(cache))
        os.replace(tmp, path)
    except OSError:  # a read-only dataset: digests are recomputed next time
        pass


def _digest(path: Path) -> str:
    return hashlib.blake2b(path.read_bytes(), digest_size=16).hexdigest()


def image_digests(root: Path, images: list[tuple[str, int, int]]) -> list[str]:
    """The digest of each (path relative to ``root``, size, mtime_ns), in order."""
    path = root / CACHE
    cache = _read_cache(path)
    out, changed = [], False
    for rel, size, mtime in images:
        hit = cache.get(rel)
        if hit is None or hit[0] != size or hit[1] != mtime:
            cache[rel] = hit = [size, mtime, _digest(root / rel)]
            changed = True
        out.append(hit[2])
    if changed:
        _write_cache(path, cache)
    return out


def verify_digests(root: Path, images: list[tuple[str, int, int]], progress=None) -> list[str]:
    """Every image read again: the ones whose bytes differ from their cached digest (an edit
    that kept the size and mtime). The cache is corrected, so the dataset hash, and every
    embedding store keyed by it, sees the change from now on.
    """
    path = root / CACHE
    cache = _read_cache(path)
    changed = []
    for i, (rel, size, mtime) in enumerate(images):
        digest = _digest(root / rel)
        hit = cache.get(rel)
        if hit is not None and hit[2] != digest:
            changed.append(rel)
        cache[rel] = [size, mtime, digest]
        if progress is not None:
            progress(i + 1, len(images))
    _write_cache(path, cache)
    return changed

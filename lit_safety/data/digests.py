"""Content digests of a dataset's images, cached by size and modification time.

The dataset hash that keys every embedding store must change when an image changes, even in
place at the same size. Hashing 342k DeepAccident JPEGs on every read would cost minutes, so each
image's digest is kept in ``<root>/.image_digests.json`` beside its size and mtime, and only new
or touched files are read again.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

CACHE = ".image_digests.json"


def image_digests(root: Path, images: list[tuple[str, int, int]]) -> list[str]:
    """The digest of each (path relative to ``root``, size, mtime_ns), in order."""
    path = root / CACHE
    try:
        cache = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, json.JSONDecodeError):
        cache = {}  # a damaged cache is rebuilt, never trusted
    out, changed = [], False
    for rel, size, mtime in images:
        hit = cache.get(rel)
        if hit is None or hit[0] != size or hit[1] != mtime:
            digest = hashlib.blake2b((root / rel).read_bytes(), digest_size=16).hexdigest()
            cache[rel] = hit = [size, mtime, digest]
            changed = True
        out.append(hit[2])
    if changed:
        try:
            tmp = path.with_name(f"{CACHE}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(cache))
            os.replace(tmp, path)
        except OSError:  # a read-only dataset: digests are recomputed next time
            pass
    return out

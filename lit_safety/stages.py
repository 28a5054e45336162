"""What the demo knows of its finished stages: a fingerprint of each one's inputs, kept on disk."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path


def file_digest(*paths) -> str:
    h = hashlib.sha256()
    for p in paths:
        p = Path(p)
        h.update(p.read_bytes() if p.is_file() else b"-")
    return h.hexdigest()[:16]


def fingerprint(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Stamps:
    """Fingerprints of finished stages, rewritten atomically after each one."""

    def __init__(self, path: Path):
        self.path = path
        self.done = json.loads(path.read_text()) if path.exists() else {}

    def current(self, stage: str, fp: str) -> bool:
        entry = self.done.get(stage)
        return isinstance(entry, dict) and entry.get("fingerprint") == fp

    def last_seconds(self) -> dict[str, float]:
        """How long each stage took when it last ran."""
        return {k: v["seconds"] for k, v in self.done.items() if isinstance(v, dict)}

    def record(self, stage: str, fp: str, seconds: float) -> None:
        self.done[stage] = {"fingerprint": fp, "seconds": round(seconds, 1)}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.done, indent=2))
        os.replace(tmp, self.path)

"""Reading the YAML files that configure a job: one mapping, only known keys.

Every spec (sweep, ensembles, closed loop) is read through ``read_mapping``, so each rejects a
non-mapping or an unknown key the same way, naming the file and the keys it allows.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml


def read_mapping(path: str | os.PathLike, allowed: set[str], error: type[Exception]) -> dict:
    """The YAML mapping in ``path``; ``error`` names the file for anything else or an unknown key."""
    raw = yaml.safe_load(Path(path).read_text())
    if not isinstance(raw, dict):
        raise error(f"{path}: expected a mapping")
    unknown = set(raw) - allowed
    if unknown:
        raise error(f"{path}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    return raw

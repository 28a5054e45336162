"""Reading the YAML files that configure a job: one mapping, only known keys.

Every spec (sweep, ensembles, closed loop) is read through ``read_mapping``, so each rejects a
non-mapping or an unknown key the same way, naming the file and the keys it allows. Values are
checked with ``require`` before any work starts; a ``ConfigError`` is a user's mistake, which the
command line prints in one line and exits 2 on.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import yaml


class ConfigError(ValueError):
    """A configuration value that cannot work: names the source, the field and what was expected."""


def require(ok: bool, source: str, field: str, expected: str, got) -> None:
    if not ok:
        raise ConfigError(f"{source}: {field}: expected {expected}, got {got!r}")


def require_positive(source: str, values: dict[str, object], minimum: float = 1) -> None:
    """Each value a number >= ``minimum`` (counts, sizes, epochs)."""
    for field, v in values.items():
        ok = isinstance(v, int | float) and not isinstance(v, bool) and v >= minimum
        require(ok, source, field, f"a number >= {minimum}", v)


NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


def require_name(source: str, field: str, name) -> None:
    """A registry-style name: it becomes part of file paths, so no separators or '..'."""
    ok = isinstance(name, str) and NAME.fullmatch(name) is not None and ".." not in name
    require(ok, source, field, "a name of letters, digits and _ . + - (no path)", name)


def read_mapping(path: str | os.PathLike, allowed: set[str], error: type[Exception]) -> dict:
    """The YAML mapping in ``path``; ``error`` names the file for anything else or an unknown key."""
    if not Path(path).is_file():
        raise error(f"{path}: no such file")
    try:
        raw = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as e:
        raise error(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        raise error(f"{path}: expected a mapping")
    unknown = set(raw) - allowed
    if unknown:
        raise error(f"{path}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    return raw

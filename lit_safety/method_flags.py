"""train's method hyper-parameter flags, without importing Lightning to list them.

The methods are LightningModules, and importing them costs seconds: ``lit-safety train --help``
took 11.6 s, almost all of it importing Lightning to read ``__init__`` signatures. The flags
(name, type, help, grouped by class) are kept in a small JSON cache keyed by the content of every
file that decides them: the methods' folder, ``help_text.py``, this file, and the installed
method plugins. A change to any of them, or a type the cache cannot name, reads the classes again.
"""

from __future__ import annotations

import hashlib
import json
import os
from importlib.metadata import entry_points
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
# the annotations a flag may carry, by their spelling in the cache: nothing is evaluated
TYPES = {
    "int": int,
    "float": float,
    "str": str,
    "bool": bool,
    "list[int]": list[int],
    "list[float]": list[float],
    "list[str]": list[str],
    "list[list[float]]": list[list[float]],
    "list[int] | None": list[int] | None,
    "list[list[float]] | None": list[list[float]] | None,
    "str | None": str | None,
    "int | None": int | None,
    "float | None": float | None,
}
SPELLING = {v: k for k, v in TYPES.items()}
Groups = list[tuple[str, dict[str, tuple[object, str]]]]


def cache_dir() -> Path:
    return Path(os.environ.get("LIT_SAFETY_CACHE", Path.home() / ".cache" / "lit_safety"))


def inputs_digest() -> str:
    """What the flags depend on: the method sources, the help reader, this file, the plugins."""
    h = hashlib.sha256()
    sources = [
        *sorted((PACKAGE / "methods").glob("*.py")),
        PACKAGE / "help_text.py",
        Path(__file__),
    ]
    for path in sources:
        h.update(path.name.encode())
        h.update(path.read_bytes())
    for ep in sorted(entry_points(group="lit_safety.methods"), key=lambda e: e.name):
        h.update(f"{ep.name}={ep.value}".encode())
    return h.hexdigest()[:16]


def method_flag_groups() -> Groups:
    """[(title, {flag: (type, help)})], from the cache or, on a miss, from the classes."""
    path = cache_dir() / f"method-flags-{inputs_digest()}.json"
    try:
        raw = json.loads(path.read_text())
        return [
            (title, {k: (TYPES[t], text) for k, (t, text) in params.items()})
            for title, params in raw
        ]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    from lit_safety.train import hyperparameter_groups  # Lightning: only on a miss

    groups = hyperparameter_groups()
    try:
        raw = [
            (title, {k: (SPELLING[t], text) for k, (t, text) in params.items()})
            for title, params in groups
        ]
    except KeyError:  # a type without a spelling here (a plugin's): read the classes every time
        return groups
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(raw))
        os.replace(tmp, path)
    except OSError:  # a read-only home: the flags are right, only slower next time
        pass
    return groups

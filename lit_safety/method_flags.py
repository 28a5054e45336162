"""What the methods take, without importing Lightning to read it.

The methods are LightningModules, and importing them costs seconds: ``lit-safety train --help``
took 11.6 s, and ``lit-safety sweep status`` 12 s, almost all of it importing Lightning to read
``__init__`` signatures. train's flags (name, type, help, grouped by class) and each method's
hyper-parameter names (which a sweep file's ``search`` and ``fixed`` are checked against) are
kept in a small JSON cache keyed by the content of every file that decides them: the methods'
folder, ``help_text.py``, this file, and the installed method plugins. A change to any of them,
or a type the cache cannot name, reads the classes again.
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
    return _catalogue()[0]


def method_hyperparameters(read_classes: bool = False) -> dict[str, frozenset[str]]:
    """Each registered method's hyper-parameter names (the data's keys left out), from the
    cache or the classes; ``read_classes``: from the classes, as before refusing a name.
    """
    return _catalogue(read_classes)[1]


def _catalogue(read_classes: bool = False) -> tuple[Groups, dict[str, frozenset[str]]]:
    path = cache_dir() / f"method-flags-{inputs_digest()}.json"
    cached = None if read_classes else _read_cache(path)
    if cached is not None:
        return cached
    from lit_safety.train import hyperparameter_groups, method_hyperparameter_names  # Lightning

    groups, methods = hyperparameter_groups(), method_hyperparameter_names()
    try:
        raw = {
            "groups": [
                (title, {k: (SPELLING[t], text) for k, (t, text) in params.items()})
                for title, params in groups
            ],
            "methods": {m: sorted(names) for m, names in methods.items()},
        }
    except KeyError:  # a type without a spelling here (a plugin's): read the classes every time
        return groups, methods
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(raw))
        os.replace(tmp, path)
    except OSError:  # a read-only home: the answers are right, only slower next time
        pass
    return groups, methods


def _read_cache(path: Path) -> tuple[Groups, dict[str, frozenset[str]]] | None:
    """The cached flags and names, or None where the file is missing, damaged or names a type
    this file cannot spell.
    """
    try:
        raw = json.loads(path.read_text())
        groups = [
            (title, {k: (TYPES[t], text) for k, (t, text) in params.items()})
            for title, params in raw["groups"]
        ]
        return groups, {m: frozenset(names) for m, names in raw["methods"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None

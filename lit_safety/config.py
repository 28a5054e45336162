"""Reading the YAML files that configure a job: one mapping, only known keys.

Every spec (sweep, ensembles, closed loop) is read through ``read_mapping``, so each rejects a
non-mapping or an unknown key the same way, naming the file and the keys it allows. Values are
checked with ``require`` before any work starts; a ``ConfigError`` is a user's mistake, which the
command line prints in one line and exits 2 on.
"""

from __future__ import annotations

import os
import re
import types
import typing
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from pathlib import Path

import yaml

from lit_safety.errors import ConfigError, read_text


def require(ok: bool, source: str, field: str, expected: str, got) -> None:
    if not ok:
        raise ConfigError(f"{source}: {field}: expected {expected}, got {got!r}")


def is_number(v) -> bool:
    """An int or a float, not a bool (YAML's ``true`` is an int to Python)."""
    return isinstance(v, int | float) and not isinstance(v, bool)


def require_positive(source: str, values: dict[str, object], minimum: float = 1) -> None:
    """Each value a number >= ``minimum`` (counts, sizes, epochs)."""
    for key, v in values.items():
        ok = is_number(v) and v >= minimum
        require(ok, source, key, f"a number >= {minimum}", v)


NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


def require_name(source: str, field: str, name) -> None:
    """A registry-style name: it becomes part of file paths, so no separators or '..'."""
    ok = isinstance(name, str) and NAME.fullmatch(name) is not None and ".." not in name
    require(ok, source, field, "a name of letters, digits and _ . + - (no path)", name)


# libyaml's safe loader where PyYAML was built with it: the same documents, 10x faster to read
SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def read_mapping(path: str | os.PathLike, allowed: set[str], error: type[Exception]) -> dict:
    """The YAML mapping in ``path``; ``error`` names the file for anything
    else or an unknown key.
    """
    if not Path(path).is_file():
        raise error(f"{path}: no such file")
    try:
        raw = yaml.load(read_text(path, error), Loader=SAFE_LOADER)
    except yaml.YAMLError as e:
        raise error(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        raise error(f"{path}: expected a mapping")
    unknown = set(raw) - allowed
    if unknown:
        raise error(f"{path}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    return raw


def matches(value, hint) -> bool:
    """Whether a YAML value has a field's annotated type: str, bool, int, float (an int too),
    ``list[X]``, ``dict[K, V]``, unions and ``None``; a type this does not know passes.
    """
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(matches(value, a) for a in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint in (int, float):
        return is_number(value) and (hint is float or isinstance(value, int))
    if hint is str:
        return isinstance(value, str)
    if origin is list or hint is list:
        return isinstance(value, list) and all(matches(v, args[0]) for v in value if args)
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            return False
        return not args or all(
            matches(k, args[0]) and matches(v, args[1]) for k, v in value.items()
        )
    return True


def describe(hint) -> str:
    """A field's type in a message: ``list[str]``, ``int | None``; a dataclass is a mapping."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " | ".join(map(describe, args))
    if args:
        return f"{origin.__name__}[{', '.join(map(describe, args))}]"
    if hint is type(None):
        return "null"
    return "mapping" if is_dataclass(hint) else getattr(hint, "__name__", str(hint))


def check_types(source: str, cls: type, raw: dict, error: type[Exception]) -> None:
    """Each value of ``raw`` has its field's annotated type (``matches``), before ``cls`` is
    built from it: a retyped value is named, not a ``TypeError`` deep in a job.
    """
    hints = typing.get_type_hints(cls)
    for key, value in raw.items():
        if key in hints and not matches(value, hints[key]):
            raise error(f"{source}: {key}: expected {describe(hints[key])}, got {value!r}")


def load_config(path: str | os.PathLike, cls: type, error: type[Exception] = ConfigError):
    """A config dataclass from a YAML file: its fields only, the required ones present, then its
    own ``check(source)``. Every spec file (ensembles, closed loop) is read this way.
    """
    names = {f.name for f in fields(cls)}
    raw = read_mapping(path, names - {"source"}, error)
    required = {
        f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING
    }
    missing = required - set(raw)
    if missing:
        raise error(f"{path}: missing key(s) {sorted(missing)}")
    check_types(str(path), cls, raw, error)
    cfg = cls(**raw, **({"source": str(path)} if "source" in names else {}))
    if hasattr(cfg, "check"):
        cfg.check(str(path))
    return cfg


LABELS = ("auto", "revised", "counterfactual", "rule")
# Lightning's names; a member trains on one device (a sweep: one process per GPU, docs)
ACCELERATORS = ("cpu", "gpu", "cuda", "mps", "auto")


def require_accelerator(source: str, accelerator) -> None:
    require(
        accelerator in ACCELERATORS,
        source,
        "accelerator",
        f"one of {', '.join(ACCELERATORS)}",
        accelerator,
    )


@dataclass(kw_only=True)
class DatasetConfig:
    """Which frames a job reads: the dataset, its embedding stores, cameras, labels, window."""

    data: str = "data/highway-demo"  # dataset folder in DeepAccident layout
    store_root: str | None = None  # where embedding stores live (default: DATA/embeddings)
    cameras: list[str] | None = None  # camera folders to use (default: the dataset's own)
    labels: str = "auto"  # revised lists, counterfactual, rule, or auto (what the data has)
    window: int = 5  # frames per segment (T)

    def scenarios(self):
        """The dataset as read (``ScenarioSet``)."""
        # pandas and the readers load only when a job reads data, not for every command's parse
        from lit_safety.data.scenarios import read_scenarios

        return read_scenarios(self.data, self.cameras, self.labels, self.window)


@dataclass(kw_only=True)
class DataConfig(DatasetConfig):
    """What every job that trains or scores shares: the dataset, its split and batch size.

    Train, sweep, ensemble and demo configs extend it, so these names, defaults and checks are
    written once, and ``datamodule`` is the one place a ``SafetyDataModule`` is built from them.
    """

    ood_towns: list[str] = field(default_factory=list)  # towns held out as ood_test
    split_seed: int = 0  # the seeded split's draw, where the dataset has no split lists
    val_fraction: float = 0.2  # of the IND scenarios, where the dataset has no split lists
    test_fraction: float = 0.2  # of the IND scenarios, likewise
    batch_size: int = 48  # segments per training step
    # per-frame labels: train and score actions on the control-matched frames only, where the
    # controls alone do not foretell the label (what vision adds). ``false``: every frame, for a
    # filter that should use what the controls tell too (docs: "A filter that only brakes")
    match_controls: bool = True
    # per-frame labels: training windows start every this many frames of each training
    # scenario (1: every frame, five times the windows of a tiling); none: the dataset's tiling.
    # Val and test keep their segments
    train_stride: int | None = None

    def check_data(self, source: str) -> None:
        require_positive(source, {"window": self.window, "batch_size": self.batch_size})
        if self.train_stride is not None:
            require_positive(source, {"train_stride": self.train_stride})
        require(self.labels in LABELS, source, "labels", f"one of {', '.join(LABELS)}", self.labels)
        for key in ("val_fraction", "test_fraction"):
            v = getattr(self, key)
            require(
                isinstance(v, int | float) and 0 <= v < 1, source, key, "a fraction in [0, 1)", v
            )
        total = self.val_fraction + self.test_fraction
        require(total < 1, source, "val_fraction + test_fraction", "less than 1", total)

    def data_fields(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(DataConfig)}

    def datamodule(self, backbones, **overrides):
        """The ``SafetyDataModule`` these settings describe (``overrides``: e.g. ``score_only``)."""
        # torch and Lightning load only when a job reads data, not for every command's parse
        from lit_safety.data.datamodule import SafetyDataModule

        return SafetyDataModule(backbones=backbones, **{**self.data_fields(), **overrides})

"""Sweep files: the pairs, the search space and the budget, checked before any training."""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from lit_safety.config import (
    ConfigError,
    DataConfig,
    check_types,
    read_mapping,
    require_accelerator,
    require_name,
    require_positive,
)
from lit_safety.members import registered_name
from lit_safety.method_flags import method_hyperparameters
from lit_safety.methods.heads import HEADS
from lit_safety.train_config import hyperparameter_names


class SweepError(ConfigError):
    """A sweep file that cannot run; raised before any training."""


@dataclass(frozen=True)
class Pair:
    method: str
    backbone: str
    head: str = "member"

    @property
    def label(self) -> str:
        return registered_name(self.method, self.backbone, self.head)


@dataclass(kw_only=True)
class SweepSpec(DataConfig):
    """Pools of members per (method, backbone[, head]) pair, over one data
    split (``DataConfig``).
    """

    name: str  # names the studies (<name>:<pair>), the pool (alias <name>-k) and sweeps/<name>.db
    pairs: list[Pair]  # [{method, backbone[, head]}, ...]; or grid: {methods, backbones, heads}
    storage: str | None = None  # Optuna storage URL (default: sqlite:///sweeps/<name>.db)
    experiment: str | None = None  # MLflow experiment of the trials (default: sweep-<name>)
    objective: str = "val/bal_acc"  # the validation metric each study maximises
    trials: int = 8  # trials per pair
    pool_size: int = 5  # the best trials per pair that join the pool
    max_epochs: int = 15  # per trial
    seed: int = 0  # the sampler's and the members' (a replicate: --seed K, pool <name>-s<K>)
    pruning: bool = True  # stop a trial whose val metric falls below the median at that epoch
    # hyper-parameters searched: {name: {low, high[, log, int]} or {choices: [...]}}
    search: dict = field(default_factory=dict)
    fixed: dict = field(default_factory=dict)  # hyper-parameters every trial takes: {name: value}
    # one method's own fixed settings, over ``fixed`` and ``search``: {method: {name: value}}.
    # A setting that helps one family and hurts another (EMA: the hyperplanes gain, the CBFs
    # lose) is fixed per method
    fixed_by_method: dict = field(default_factory=dict)
    accelerator: str = "cpu"  # where each trial trains (TrainConfig.accelerator)
    source: str = "sweep"

    @property
    def storage_url(self) -> str:
        return self.storage or f"sqlite:///{Path('sweeps').resolve() / (self.name + '.db')}"

    @property
    def experiment_name(self) -> str:
        return self.experiment or f"sweep-{self.name}"

    def study_name(self, pair: Pair) -> str:
        return f"{self.name}:{pair.label}"

    def replicate(self, seed: int) -> SweepSpec:
        """The same sweep trained again with another seed (sampler and members): its own studies
        and its own pool, ``<name>-s<seed>``. Pools of replicates tell whether a result is the
        recipe's or one training's (a closed-loop filter's ``pools:``).
        """
        return replace(self, seed=seed, name=f"{self.name}-s{seed}")


def _check_range(src: str, key: str, rule) -> None:
    if isinstance(rule, dict):
        extra = set(rule) - {"low", "high", "log", "choices", "int"}
        if extra:
            raise SweepError(
                f"{src}: search.{key} has unknown field(s) {sorted(extra)}; use low/high/log/int "
                "or choices"
            )
        if "choices" in rule:
            if not isinstance(rule["choices"], list) or not rule["choices"]:
                raise SweepError(f"{src}: search.{key}.choices must be a non-empty list")
            return
        if "low" not in rule or "high" not in rule:
            raise SweepError(f"{src}: search.{key} needs low and high (or choices)")
        low, high = rule["low"], rule["high"]
        if not all(isinstance(v, int | float) for v in (low, high)) or not low < high:
            raise SweepError(
                f"{src}: search.{key} range [{low}, {high}] must have numbers with low < high"
            )
        if rule.get("log") and low <= 0:
            raise SweepError(f"{src}: search.{key} is log-scaled, so low must be > 0 (got {low})")


def listed(src: str, field: str, value) -> list:
    """A list of the spec, or a ``SweepError`` naming the field."""
    if not isinstance(value, list):
        raise SweepError(f"{src}: {field}: expected a list, got {value!r}")
    return value


def read_pair(src: str, raw) -> Pair:
    """One (method, backbone[, head]) of ``pairs`` or ``grid``, its fields strings."""
    allowed = {"method", "backbone", "head"}
    ok = isinstance(raw, dict) and {"method", "backbone"} <= set(raw) <= allowed
    if not ok or not all(isinstance(v, str) for v in raw.values()):
        raise SweepError(
            f"{src}: pairs: expected {{method: name, backbone: name[, head: name]}}, got {raw!r}"
        )
    return Pair(**raw)


def load_spec(path: str | os.PathLike) -> SweepSpec:
    """Read and check a sweep file: every error is raised here, before any training."""
    src = str(path)
    raw = read_mapping(
        path, {f.name for f in fields(SweepSpec)} - {"source"} | {"grid"}, SweepError
    )
    if "name" not in raw:
        raise SweepError(f"{src}: 'name' is required (it names the studies and the pool)")
    pairs = [read_pair(src, p) for p in listed(src, "pairs", raw.get("pairs", []))]
    grid = raw.get("grid")
    if grid:
        if not isinstance(grid, dict):
            raise SweepError(f"{src}: grid: expected {{methods: [...], backbones: [...]}}")
        bad = set(grid) - {"methods", "backbones", "heads"}
        if bad:
            raise SweepError(
                f"{src}: grid has unknown key(s) {sorted(bad)}; use methods, backbones, heads"
            )
        pairs += [
            read_pair(src, {"method": m, "backbone": b, "head": h})
            for m in listed(src, "grid.methods", grid.get("methods"))
            for b in listed(src, "grid.backbones", grid.get("backbones"))
            for h in listed(src, "grid.heads", grid.get("heads", ["member"]))
        ]
    if not pairs:
        raise SweepError(f"{src}: no pairs: give 'pairs' or 'grid'")

    _check_methods(src, pairs, raw)
    for key, rule in (raw.get("search") or {}).items():
        _check_range(src, key, rule)
    check_types(src, SweepSpec, {k: v for k, v in raw.items() if k != "pairs"}, SweepError)
    spec = SweepSpec(
        pairs=pairs,
        source=src,
        **{k: v for k, v in raw.items() if k not in ("pairs", "grid") and v is not None},
    )
    spec.check_data(src)
    require_name(src, "name", spec.name)  # it names the studies, the pool and sweeps/<name>.db
    require_accelerator(src, spec.accelerator)
    require_positive(
        src, {"trials": spec.trials, "pool_size": spec.pool_size, "max_epochs": spec.max_epochs}
    )
    for pair in spec.pairs:
        require_name(src, "pairs.backbone", pair.backbone)
    if spec.trials < spec.pool_size:
        raise SweepError(
            f"{src}: trials ({spec.trials}) must be at least pool_size ({spec.pool_size})"
        )
    return spec


def _check_methods(src: str, pairs: list[Pair], raw: dict) -> None:
    """Every pair's method and head registered, and every searched or fixed name a method's
    hyper-parameter. Checked against the cached names (``method_flags``: no Lightning); where
    the cache lacks one, against the classes, before anything is refused.
    """
    named = {}
    for section in ("search", "fixed"):
        if not isinstance(raw.get(section) or {}, dict):
            raise SweepError(f"{src}: {section}: expected a mapping of hyper-parameters")
        named[section] = set(raw.get(section) or {})
    by_method = raw.get("fixed_by_method") or {}
    if not isinstance(by_method, dict) or not all(isinstance(v, dict) for v in by_method.values()):
        raise SweepError(
            f"{src}: fixed_by_method: expected {{method: {{hyper-parameter: value}}}}, "
            f"got {by_method!r}"
        )

    def all_known(methods: dict[str, frozenset[str]]) -> bool:
        known = set().union(*methods.values())
        return (
            all(p.method in methods for p in pairs)
            and all(n <= known for n in named.values())
            and all(m in methods and set(v) <= methods[m] for m, v in by_method.items())
        )

    methods = method_hyperparameters()
    if not all_known(methods):
        methods = method_hyperparameters(read_classes=True)
    for p in pairs:
        if p.method not in methods:
            raise SweepError(f"{src}: unknown method {p.method!r}; known: {sorted(methods)}")
        if p.head not in HEADS:
            raise SweepError(
                f"{src}: unknown head {p.head!r} for {p.label}; known: {sorted(HEADS)}"
            )
    known = set().union(*methods.values())
    for section, names in named.items():
        if names - known:
            raise SweepError(
                f"{src}: {section} names unknown hyper-parameter(s) {sorted(names - known)}; "
                f"known: {sorted(known)}"
            )
    swept = {p.method for p in pairs}
    for method, values in by_method.items():
        if method not in swept:
            raise SweepError(
                f"{src}: fixed_by_method.{method}: no pair trains {method!r}; "
                f"the pairs' methods: {sorted(swept)}"
            )
        if set(values) - methods[method]:
            raise SweepError(
                f"{src}: fixed_by_method.{method} names hyper-parameter(s) "
                f"{sorted(set(values) - methods[method])} that {method} does not take; "
                f"it takes: {sorted(methods[method])}"
            )


def sample_hparams(trial, spec: SweepSpec, pair: Pair) -> dict:
    """Sample the search space; names a method does not take are left out for it, and so are
    names its ``fixed_by_method`` entry fixes.
    """
    allowed = hyperparameter_names(pair.method)
    own = spec.fixed_by_method.get(pair.method, {})
    out = {k: v for k, v in spec.fixed.items() if k in allowed} | own
    out["head"] = pair.head
    for key, rule in sorted(spec.search.items()):
        if key not in allowed or key in own:
            continue
        if not isinstance(rule, dict):
            out[key] = rule
        elif "choices" in rule:
            out[key] = trial.suggest_categorical(key, rule["choices"])
        elif rule.get("int") or (
            isinstance(rule["low"], int) and isinstance(rule["high"], int) and not rule.get("log")
        ):
            out[key] = trial.suggest_int(key, rule["low"], rule["high"], log=bool(rule.get("log")))
        else:
            out[key] = trial.suggest_float(
                key, float(rule["low"]), float(rule["high"]), log=bool(rule.get("log"))
            )
    return out

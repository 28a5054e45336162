"""Optuna sweeps that grow a pool of members per (method, backbone[, head]).

    lit-safety sweep sweeps/demo.yaml            # run (or resume) every pair's study
    lit-safety sweep status sweeps/demo.yaml     # trials, best value and pool per pair

One study per pair, in ``storage`` (default: SQLite at ``sweeps/<name>.db``; any RDB URL such as
``postgresql://…`` lets workers on several machines share the studies; ``journal:PATH`` uses an
Optuna journal file). Each trial trains one member with its own seed and sampled
hyper-parameters, as an MLflow run nested under the study's parent run. When a study has its
trials, the best ``pool_size`` become the pool: registered versions tagged ``pool=<name>`` with
aliases ``<name>-1`` … ``<name>-k``. Re-running resumes: finished trials are kept, a trial
killed mid-way is marked FAIL and not counted, and registration is idempotent.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from lit_safety.methods import method_class, method_names
from lit_safety.train import DATA_KEYS, TrainConfig, hyperparameter_defaults

SPEC_KEYS = {
    "name", "data", "store_root", "ood_towns", "storage", "experiment", "objective", "trials",
    "pool_size", "max_epochs", "batch_size", "seed", "pruning", "pairs", "grid", "search", "fixed",
}  # fmt: skip


class SweepError(ValueError):
    """A sweep file that cannot run; raised before any training."""


@dataclass(frozen=True)
class Pair:
    method: str
    backbone: str
    head: str = "member"

    @property
    def label(self) -> str:
        return f"{self.method}-{self.backbone}" + ("" if self.head == "member" else f"-{self.head}")


@dataclass
class SweepSpec:
    name: str
    pairs: list[Pair]
    data: str = "data/highway-demo"
    store_root: str | None = None
    ood_towns: list[str] = field(default_factory=list)
    storage: str | None = None
    experiment: str | None = None
    objective: str = "val/action_bal_acc"
    trials: int = 8
    pool_size: int = 5
    max_epochs: int = 15
    batch_size: int = 48
    seed: int = 0
    pruning: bool = True
    search: dict = field(default_factory=dict)
    fixed: dict = field(default_factory=dict)
    source: str = "sweep"

    @property
    def storage_url(self) -> str:
        return self.storage or f"sqlite:///{Path('sweeps').resolve() / (self.name + '.db')}"

    @property
    def experiment_name(self) -> str:
        return self.experiment or f"sweep-{self.name}"

    def study_name(self, pair: Pair) -> str:
        return f"{self.name}:{pair.label}"


def _check_range(src: str, key: str, rule) -> None:
    if isinstance(rule, dict):
        extra = set(rule) - {"low", "high", "log", "choices", "int"}
        if extra:
            raise SweepError(
                f"{src}: search.{key} has unknown field(s) {sorted(extra)}; use low/high/log/int or choices"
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


def load_spec(path: str | os.PathLike) -> SweepSpec:
    """Read and check a sweep file: every error is raised here, before any training."""
    src = str(path)
    raw = yaml.safe_load(Path(path).read_text())
    if not isinstance(raw, dict):
        raise SweepError(f"{src}: expected a mapping")
    unknown = set(raw) - SPEC_KEYS
    if unknown:
        raise SweepError(f"{src}: unknown key(s) {sorted(unknown)}; allowed: {sorted(SPEC_KEYS)}")
    if "name" not in raw:
        raise SweepError(f"{src}: 'name' is required (it names the studies and the pool)")
    pairs = [Pair(**p) for p in raw.get("pairs", [])]
    grid = raw.get("grid")
    if grid:
        bad = set(grid) - {"methods", "backbones", "heads"}
        if bad:
            raise SweepError(
                f"{src}: grid has unknown key(s) {sorted(bad)}; use methods, backbones, heads"
            )
        pairs += [
            Pair(m, b, h)
            for m in grid["methods"]
            for b in grid["backbones"]
            for h in grid.get("heads", ["member"])
        ]
    if not pairs:
        raise SweepError(f"{src}: no pairs: give 'pairs' or 'grid'")
    from lit_safety.methods.base import HEADS

    for p in pairs:
        if p.method not in method_names():
            raise SweepError(f"{src}: unknown method {p.method!r}; known: {method_names()}")
        if p.head not in HEADS:
            raise SweepError(
                f"{src}: unknown head {p.head!r} for {p.label}; known: {sorted(HEADS)}"
            )
    known = set(hyperparameter_defaults())
    for section in ("search", "fixed"):
        bad = set(raw.get(section) or {}) - known
        if bad:
            raise SweepError(
                f"{src}: {section} names unknown hyper-parameter(s) {sorted(bad)}; known: {sorted(known)}"
            )
    for key, rule in (raw.get("search") or {}).items():
        _check_range(src, key, rule)
    spec = SweepSpec(
        pairs=pairs,
        source=src,
        **{k: v for k, v in raw.items() if k not in ("pairs", "grid") and v is not None},
    )
    if spec.trials < spec.pool_size:
        raise SweepError(
            f"{src}: trials ({spec.trials}) must be at least pool_size ({spec.pool_size})"
        )
    return spec


def sample_hparams(trial, spec: SweepSpec, pair: Pair) -> dict:
    """Sample the search space; names a method does not take are left out for it."""
    allowed = method_class(pair.method).hyperparameter_names() - DATA_KEYS
    out = {k: v for k, v in spec.fixed.items() if k in allowed}
    out["head"] = pair.head
    for key, rule in sorted(spec.search.items()):
        if key not in allowed:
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


def open_storage(url: str):
    import optuna

    if url.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend

        path = Path(url.removeprefix("journal:"))
        path.parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    if url.startswith("sqlite:///"):
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    engine = (
        {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {"pool_pre_ping": True}
    )
    # heartbeats: a trial whose process died is failed by the next worker, never counted twice
    return optuna.storages.RDBStorage(
        url, engine_kwargs=engine, heartbeat_interval=10, grace_period=30
    )


def fail_dead_local_trials(study) -> None:
    """Journal files have no heartbeat: fail RUNNING trials whose process on this host is gone."""
    from optuna.trial import TrialState

    host = socket.gethostname()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        owner = t.user_attrs.get("worker", "")
        name, _, pid = owner.rpartition(":")
        if name == host and pid.isdigit() and not _alive(int(pid)):
            study._storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def create_study(spec: SweepSpec, pair: Pair):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    pruner = (
        optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=3)
        if spec.pruning
        else optuna.pruners.NopPruner()
    )
    return optuna.create_study(
        study_name=spec.study_name(pair), storage=open_storage(spec.storage_url), direction="maximize",
        sampler=optuna.samplers.TPESampler(seed=spec.seed), pruner=pruner, load_if_exists=True,
    )  # fmt: skip


def counted(study) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


def best_value(study) -> float | None:
    try:
        return study.best_value
    except ValueError:
        return None

"""Optuna sweeps that grow a pool of members per (method, backbone[, head]).

    lit-safety sweep run sweeps/demo.yaml        # run (or resume) every pair's study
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
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path

import lightning as L

from lit_safety.config import ConfigError, DataConfig, read_mapping, require_name, require_positive
from lit_safety.data.datamodule import SafetyDataModule
from lit_safety.members import client, create_version, pool_alias, pool_versions, registered_name
from lit_safety.methods import method_class, method_names
from lit_safety.train import DATA_KEYS, TrainConfig, hyperparameter_defaults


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
    """Pools of members per (method, backbone[, head]) pair, over one data split (``DataConfig``)."""

    name: str
    pairs: list[Pair]
    storage: str | None = None
    experiment: str | None = None
    objective: str = "val/bal_acc"
    trials: int = 8
    pool_size: int = 5
    max_epochs: int = 15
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
    raw = read_mapping(
        path, {f.name for f in fields(SweepSpec)} - {"source"} | {"grid"}, SweepError
    )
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
    spec.check_data(src)
    require_positive(src, {"trials": spec.trials, "pool_size": spec.pool_size,
                           "max_epochs": spec.max_epochs})  # fmt: skip
    for pair in spec.pairs:
        require_name(src, "pairs.backbone", pair.backbone)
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
    from lit_safety.members import sqlite_init_lock

    engine = (
        {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {"pool_pre_ping": True}
    )
    with (
        sqlite_init_lock(url),
        warnings.catch_warnings(),
    ):  # first-time schema creation, one process at a time
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        # heartbeats: a trial whose process died is failed by the next worker, never counted twice
        return optuna.storages.RDBStorage(
            url, engine_kwargs=engine, heartbeat_interval=10, grace_period=30
        )


def fail_dead_local_trials(study) -> None:
    """Fail RUNNING trials whose process on this host is gone (journal files have no heartbeat)."""
    from optuna.trial import TrialState

    host = socket.gethostname()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        owner = t.user_attrs.get("worker", "")
        name, _, pid = owner.rpartition(":")
        if name == host and pid.isdigit() and not _alive(int(pid)):
            study._storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL)


def end_orphan_runs(spec: SweepSpec, study) -> int:
    """End as FAILED the MLflow runs of this study whose trial no longer runs (a killed worker's),
    so the UI never shows them RUNNING forever. Returns how many were ended.
    """
    from optuna.trial import TrialState

    from lit_safety.members import client, experiment_id

    running = {t.number for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))}
    c = client()
    runs = c.search_runs([experiment_id(spec.experiment_name)],
                         filter_string=f"tags.`optuna.study` = '{study.study_name}' and attributes.status = 'RUNNING'")  # fmt: skip
    ended = 0
    for run in runs:
        trial = run.data.tags.get("optuna.trial")
        if trial is not None and trial.isdigit() and int(trial) not in running:
            c.set_terminated(run.info.run_id, "FAILED")
            ended += 1
    return ended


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


OVER_BUDGET = "over_budget"  # a trial started past the budget by a concurrent worker: not counted


def counted(study) -> int:
    """Finished trials of the budget."""
    from optuna.trial import TrialState

    states = (TrialState.COMPLETE, TrialState.PRUNED)
    return sum(
        not t.user_attrs.get(OVER_BUDGET) for t in study.get_trials(deepcopy=False, states=states)
    )


def over_budget(study, trial, budget: int) -> bool:
    """Do ``budget`` trials numbered before this one already count (finished or running)?

    Workers on one study draw trial numbers from the storage, so the budget holds exactly with N
    workers: a trial that finds the budget taken by lower numbers ends at once, uncounted.
    """
    from optuna.trial import TrialState

    states = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)
    ahead = [t for t in study.get_trials(deepcopy=False, states=states)
             if t.number < trial.number and not t.user_attrs.get(OVER_BUDGET)]  # fmt: skip
    return len(ahead) >= budget


def best_value(study) -> float | None:
    try:
        return study.best_value
    except ValueError:
        return None


def check_objective(spec: SweepSpec) -> None:
    for pair in spec.pairs:
        kinds = ("state", "action") if method_class(pair.method).has_barrier else ("action",)
        allowed = {"val/bal_acc"} | {
            f"val/{k}_{m}" for k in kinds for m in ("safe_acc", "unsafe_acc", "bal_acc")
        }
        if spec.objective not in allowed:
            raise SweepError(f"{spec.source}: objective {spec.objective!r} is not logged by {pair.method}; "
                             f"choose one of {sorted(allowed)}")  # fmt: skip


class OptunaPruning(L.Callback):
    """Reports the objective each epoch and prunes hopeless trials (Optuna's median rule)."""

    def __init__(self, trial, monitor: str):
        self.trial, self.monitor, self.run_id = trial, monitor, None

    def on_validation_end(self, trainer, module) -> None:
        import optuna

        value = trainer.callback_metrics.get(self.monitor)
        if trainer.sanity_checking or value is None:
            return
        self.trial.report(float(value), trainer.current_epoch)
        if self.trial.should_prune():
            self.run_id = getattr(trainer.logger, "run_id", None)
            raise optuna.TrialPruned(f"pruned at epoch {trainer.current_epoch}")


def _parent_run(spec: SweepSpec, study) -> str | None:
    from lit_safety.members import client, experiment_id

    run_id = study.user_attrs.get("mlflow_parent_run")
    if run_id:
        return run_id
    c = client()
    run = c.create_run(experiment_id(spec.experiment_name), run_name=study.study_name,
                       tags={"sweep": spec.name, "optuna.study": study.study_name})  # fmt: skip
    c.log_param(run.info.run_id, "sweep_file", spec.source)
    study.set_user_attr("mlflow_parent_run", run.info.run_id)
    return run.info.run_id


def run_pair(spec: SweepSpec, pair: Pair, datamodule, register: bool = True, log=print) -> None:
    import optuna
    from optuna.trial import TrialState

    from lit_safety.members import client
    from lit_safety.train import member_tags, train_member

    study = create_study(spec, pair)
    fail_dead_local_trials(study)  # now, not after the RDB heartbeat's grace period
    end_orphan_runs(spec, study)
    parent = _parent_run(spec, study)
    worker = f"{socket.gethostname()}:{os.getpid()}"
    started, durations = time.time(), []

    def objective(trial) -> float:
        if over_budget(study, trial, spec.trials):
            trial.set_user_attr(OVER_BUDGET, True)
            study.stop()
            raise optuna.TrialPruned("the trial budget is taken by other workers")
        t0 = time.time()
        seed = spec.seed * 1000 + trial.number
        trial.set_user_attr("worker", worker)
        trial.set_user_attr("seed", seed)
        pruning = [OptunaPruning(trial, spec.objective)] if spec.pruning else []
        cfg = TrainConfig(
            method=pair.method, backbone=pair.backbone, seed=seed, **spec.data_fields(), max_epochs=spec.max_epochs,
            hparams=sample_hparams(trial, spec, pair), experiment=spec.experiment_name, register=False,
            parent_run_id=parent, run_name=f"{pair.label}-t{trial.number}", progress=False,
            tags={"sweep": spec.name, "optuna.study": study.study_name, "optuna.trial": str(trial.number)},
        )  # fmt: skip
        try:
            r = train_member(cfg, datamodule=datamodule, callbacks=pruning)
        except optuna.TrialPruned:
            if pruning[0].run_id:
                client().set_terminated(pruning[0].run_id, "KILLED")
            raise
        finally:
            durations.append(time.time() - t0)
        trial.set_user_attr("run_id", r.run_id)
        trial.set_user_attr("folder", str(r.folder))
        trial.set_user_attr("member_tags", member_tags(cfg, r.model, datamodule, r.metrics))
        return r.metrics[spec.objective]

    def progress(study, trial) -> None:
        done = counted(study)
        left = max(spec.trials - done, 0)
        eta = left * (sum(durations) / max(len(durations), 1))
        best = best_value(study)
        log(f"[sweep {spec.name}] {pair.label}: {done}/{spec.trials} trials "
            f"(#{trial.number} {trial.state.name.lower()}), best {spec.objective} "
            f"{'n/a' if best is None else f'{best:.4f}'}, ETA {eta:.0f} s", flush=True)  # fmt: skip

    left = spec.trials - counted(study)
    if left > 0:
        stop = optuna.study.MaxTrialsCallback(
            spec.trials, states=(TrialState.COMPLETE, TrialState.PRUNED)
        )
        study.optimize(objective, n_trials=left, callbacks=[stop, progress], gc_after_trial=False)
    else:
        log(
            f"[sweep {spec.name}] {pair.label}: {counted(study)}/{spec.trials} trials already done",
            flush=True,
        )
    if counted(study) >= spec.trials and parent:  # the study's parent run ends with its budget
        _retry(client().set_terminated, parent, "FINISHED")
    if register and counted(study) >= spec.trials:
        pool = register_pool(spec, pair, study)
        log(f"[sweep {spec.name}] {pair.label}: pool {spec.name} = versions {[v for v, _ in pool]}"
            f" ({time.time() - started:.0f} s)", flush=True)  # fmt: skip


def _retry(fn, *args, attempts: int = 8):
    """Registry writes from several workers can collide (a tag written twice at once): retry."""
    for i in range(attempts):
        try:
            return fn(*args)
        except Exception:
            if i == attempts - 1:
                raise
            time.sleep(0.2 * (i + 1))


def _delete_version(c, name: str, version) -> None:
    """Delete a duplicate version; the other worker that saw it may have deleted it first."""
    from mlflow.exceptions import MlflowException

    for i in range(8):
        try:
            return c.delete_model_version(name, version)
        except MlflowException as e:
            if e.error_code == "RESOURCE_DOES_NOT_EXIST":
                return None
            if i == 7:
                raise
            time.sleep(0.2 * (i + 1))


def register_pool(spec: SweepSpec, pair: Pair, study) -> list[tuple[str, int]]:
    """Register the best ``pool_size`` trials (once each) and point the pool's aliases at them."""
    from optuna.trial import TrialState

    c = client()
    name = registered_name(pair.method, pair.backbone, pair.head)
    complete = [
        t
        for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        if "run_id" in t.user_attrs
    ]
    best = sorted(complete, key=lambda t: (-t.value, t.number))[: spec.pool_size]
    pool_tag = f"pool.{spec.name}"

    def versions():
        if not c.search_registered_models(f"name = '{name}'", max_results=1):
            return []
        return c.search_model_versions(f"name = '{name}'")

    chosen = []
    for rank, t in enumerate(best, start=1):
        key = f"{study.study_name}#{t.number}"
        same = sorted(
            (mv for mv in versions() if mv.tags.get("trial_key") == key),
            key=lambda mv: int(mv.version),
        )
        if not same:
            tags = {**t.user_attrs["member_tags"], "trial_key": key, "sweep": spec.name}
            _retry(create_version, t.user_attrs["run_id"], name, tags)
            same = sorted(
                (mv for mv in versions() if mv.tags.get("trial_key") == key),
                key=lambda mv: int(mv.version),
            )
        for extra in same[1:]:  # another worker registered it at the same moment: keep the first
            _delete_version(c, name, extra.version)
        version = str(same[0].version)
        _retry(c.set_model_version_tag, name, version, pool_tag, str(rank))
        _retry(c.set_registered_model_alias, name, pool_alias(spec.name, rank), version)
        chosen.append((version, t.number))
    keep = {v for v, _ in chosen}
    for mv in versions():
        if pool_tag in mv.tags and str(mv.version) not in keep:
            _retry(c.delete_model_version_tag, name, mv.version, pool_tag)
    return chosen


def run_sweep(spec: SweepSpec, register: bool = True, log=print) -> None:
    check_objective(spec)
    modules: dict[str, SafetyDataModule] = {}
    for pair in spec.pairs:
        if pair.backbone not in modules:  # one in-memory copy of each store, shared by its trials
            modules[pair.backbone] = spec.datamodule([pair.backbone])
            modules[pair.backbone].setup()
        run_pair(spec, pair, modules[pair.backbone], register=register, log=log)


def sweep_status(spec: SweepSpec):
    import optuna
    import pandas as pd

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = open_storage(spec.storage_url)
    names = {s.study_name for s in optuna.get_all_study_summaries(storage)}
    c = client()
    rows = []
    for pair in spec.pairs:
        row = {
            "pair": pair.label,
            "complete": 0,
            "pruned": 0,
            "failed": 0,
            "running": 0,
            "best": None,
            "pool": "",
        }
        if spec.study_name(pair) in names:
            study = optuna.load_study(study_name=spec.study_name(pair), storage=storage)
            for t in study.get_trials(deepcopy=False):
                key = {
                    "COMPLETE": "complete",
                    "PRUNED": "pruned",
                    "FAIL": "failed",
                    "RUNNING": "running",
                }.get(t.state.name)
                if key and not t.user_attrs.get(OVER_BUDGET):  # past the budget: not a trial of it
                    row[key] += 1
            row["best"] = best_value(study)
        name = registered_name(pair.method, pair.backbone, pair.head)
        if c.search_registered_models(f"name = '{name}'", max_results=1):
            aliases = c.get_registered_model(name).aliases
            pool = pool_versions(aliases, spec.name)
            row["pool"] = " ".join(f"v{v}" for _, v in pool)
        rows.append(row)
    return pd.DataFrame(rows)

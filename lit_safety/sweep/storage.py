"""Where the studies live (SQLite, PostgreSQL, a journal file) and how their trials are counted.

The budget holds exactly with N workers on one study, and what a killed worker left behind (a
RUNNING trial, an MLflow run) is failed, never counted.
"""

from __future__ import annotations

import os
import socket
import time
import warnings
from pathlib import Path

import optuna
import sqlalchemy
from optuna.storages.journal import JournalFileBackend
from optuna.trial import TrialState

from lit_safety.locks import sqlite_init_lock
from lit_safety.members import client, experiment_id
from lit_safety.methods import method_class
from lit_safety.sweep.spec import Pair, SweepError, SweepSpec


def open_storage(url: str):
    if url.startswith("journal:"):
        path = Path(url.removeprefix("journal:"))
        path.parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))

    sqlite = url.startswith("sqlite")
    engine = {"connect_args": {"timeout": 60}} if sqlite else {"pool_pre_ping": True}

    def connect():
        with sqlite_init_lock(url), warnings.catch_warnings():  # SQLite: one process at a time
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            # heartbeats: a trial whose process died is failed by the next worker, never
            # counted twice
            return optuna.storages.RDBStorage(
                url, engine_kwargs=engine, heartbeat_interval=10, grace_period=30
            )

    # a server database: workers on other hosts create the first schema at the same moment,
    # and the loser's CREATE fails; the schema is there on the next try
    return retry(connect, attempts=1 if sqlite else 5, on=sqlalchemy.exc.DBAPIError, delay=0.5)


def retry(fn, *args, attempts: int = 8, on=Exception, done_if=lambda e: False, delay=0.2):
    """``fn(*args)``, tried again after an ``on`` error (workers on one registry or database
    collide); an error that ``done_if`` accepts means another worker did the work: None.
    """
    for i in range(attempts):
        try:
            return fn(*args)
        except on as e:
            if done_if(e):
                return None
            if i == attempts - 1:
                raise
            time.sleep(delay * (i + 1))


def fail_dead_local_trials(study) -> None:
    """Fail RUNNING trials whose process on this host is gone (journal files have no heartbeat)."""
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
    running = {t.number for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))}
    c = client()
    runs = c.search_runs(
        [experiment_id(spec.experiment_name)],
        filter_string=(
            f"tags.`optuna.study` = '{study.study_name}' and attributes.status = 'RUNNING'"
        ),
    )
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
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    pruner = (
        optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=3)
        if spec.pruning
        else optuna.pruners.NopPruner()
    )
    return optuna.create_study(
        study_name=spec.study_name(pair),
        storage=open_storage(spec.storage_url),
        direction="maximize",
        sampler=optuna.samplers.TPESampler(seed=spec.seed),
        pruner=pruner,
        load_if_exists=True,
    )


OVER_BUDGET = "over_budget"  # a trial started past the budget by a concurrent worker: not counted


def counted(study) -> int:
    """Finished trials of the budget."""
    states = (TrialState.COMPLETE, TrialState.PRUNED)
    return sum(
        not t.user_attrs.get(OVER_BUDGET) for t in study.get_trials(deepcopy=False, states=states)
    )


def over_budget(study, trial, budget: int) -> bool:
    """Do ``budget`` trials numbered before this one already count (finished or running)?

    Workers on one study draw trial numbers from the storage, so the budget holds exactly with N
    workers: a trial that finds the budget taken by lower numbers ends at once, uncounted.
    """
    states = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)
    ahead = [
        t
        for t in study.get_trials(deepcopy=False, states=states)
        if t.number < trial.number and not t.user_attrs.get(OVER_BUDGET)
    ]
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
            raise SweepError(
                f"{spec.source}: objective {spec.objective!r} is not logged by {pair.method}; "
                f"choose one of {sorted(allowed)}"
            )

"""The trial loop: one member per trial, nested MLflow runs, pruning, then the pool."""

from __future__ import annotations

import os
import socket
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from multiprocessing import get_context

import lightning as L
import optuna
import torch
from optuna.trial import TrialState

from lit_safety.data.datamodule import SafetyDataModule
from lit_safety.members import client, experiment_id
from lit_safety.sweep.pools import register_pool
from lit_safety.sweep.spec import Pair, SweepSpec, sample_hparams
from lit_safety.sweep.storage import (
    OVER_BUDGET,
    best_value,
    check_objective,
    counted,
    create_study,
    end_orphan_runs,
    fail_dead_local_trials,
    over_budget,
    retry,
)
from lit_safety.train import TrainConfig, member_tags, train_member


class OptunaPruning(L.Callback):
    """Reports the objective each epoch and prunes hopeless trials (Optuna's median rule)."""

    def __init__(self, trial, monitor: str):
        self.trial, self.monitor, self.run_id = trial, monitor, None

    def on_validation_end(self, trainer, module) -> None:
        value = trainer.callback_metrics.get(self.monitor)
        if trainer.sanity_checking or value is None:
            return
        self.trial.report(float(value), trainer.current_epoch)
        if self.trial.should_prune():
            self.run_id = getattr(trainer.logger, "run_id", None)
            raise optuna.TrialPruned(f"pruned at epoch {trainer.current_epoch}")


def _parent_run(spec: SweepSpec, study) -> str | None:
    run_id = study.user_attrs.get("mlflow_parent_run")
    if run_id:
        return run_id
    c = client()
    run = c.create_run(
        experiment_id(spec.experiment_name),
        run_name=study.study_name,
        tags={"sweep": spec.name, "optuna.study": study.study_name},
    )
    c.log_param(run.info.run_id, "sweep_file", spec.source)
    c.log_dict(run.info.run_id, asdict(spec), "sweep.yaml")  # the resolved spec, defaults and all
    study.set_user_attr("mlflow_parent_run", run.info.run_id)
    return run.info.run_id


def run_pair(spec: SweepSpec, pair: Pair, datamodule, register: bool = True, log=print) -> None:
    """Run one pair's study to its budget, then register its pool.

    One function (63 lines): the trial objective is a closure over the study, its parent run and
    the shared datamodule, which a split would have to pass around.
    """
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
            method=pair.method,
            backbone=pair.backbone,
            seed=seed,
            **spec.data_fields(),
            max_epochs=spec.max_epochs,
            hparams=sample_hparams(trial, spec, pair),
            experiment=spec.experiment_name,
            register=False,
            parent_run_id=parent,
            run_name=f"{pair.label}-t{trial.number}",
            progress=False,
            tags={
                "sweep": spec.name,
                "optuna.study": study.study_name,
                "optuna.trial": str(trial.number),
            },
            accelerator=spec.accelerator,
        )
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
        log(
            f"[sweep {spec.name}] {pair.label}: {done}/{spec.trials} trials "
            f"(#{trial.number} {trial.state.name.lower()}), best {spec.objective} "
            f"{'n/a' if best is None else f'{best:.4f}'}, ETA {eta:.0f} s",
            flush=True,
        )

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
        retry(client().set_terminated, parent, "FINISHED")
    if register and counted(study) >= spec.trials:
        pool = register_pool(spec, pair, study)
        log(
            f"[sweep {spec.name}] {pair.label}: pool {spec.name} = versions {[v for v, _ in pool]}"
            f" ({time.time() - started:.0f} s)",
            flush=True,
        )


def sweep_workers(requested: int, pairs: int) -> int:
    """The thread policy: ``requested`` processes, or (0) one per core and at most one per pair.

    Member steps are small (batch 48), so a second torch thread in one process gave 1.25x
    for 1.67x the CPU, and under load it ran 4-30x slower; a second process gives 1.5x.
    """
    return requested if requested > 0 else max(1, min(os.cpu_count() or 1, pairs))


def run_sweep(spec: SweepSpec, register: bool = True, log=print, workers: int = 1) -> None:
    """Run every pair's study; ``workers`` (0: ``sweep_workers``) > 1 runs the pairs in that many
    processes.

    Each process takes whole pairs (pair i goes to process i mod N) and one torch thread per
    share of the cores, so a study's trials stay sequential and the same spec gives the same
    pools whatever the order the processes finish in. (Several processes on one study, as on
    several machines, also work: the budget holds, but the trials then depend on timing.)
    """
    check_objective(spec)
    workers = sweep_workers(workers, len(spec.pairs))
    if workers <= 1:
        _run_pairs(spec, spec.pairs, register, log)
        return
    threads = max(1, (os.cpu_count() or 1) // workers)
    shares = [spec.pairs[i::workers] for i in range(workers)]
    log(
        f"[sweep {spec.name}] {len(spec.pairs)} pairs in {workers} processes, {threads} torch "
        f"thread(s) each",
        flush=True,
    )
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        jobs = [pool.submit(_worker, spec, share, register, threads) for share in shares if share]
        for job in jobs:
            job.result()  # a worker's error is raised here


def _worker(spec: SweepSpec, pairs: list[Pair], register: bool, threads: int) -> None:
    """One sweep process: its progress lines go to the terminal the sweep was started from."""
    torch.set_num_threads(threads)
    _run_pairs(spec, pairs, register, print)


def _run_pairs(spec: SweepSpec, pairs: list[Pair], register: bool, log) -> None:
    modules: dict[str, SafetyDataModule] = {}
    for pair in pairs:
        if pair.backbone not in modules:  # one in-memory copy of each store, shared by its trials
            modules[pair.backbone] = spec.datamodule([pair.backbone])
            modules[pair.backbone].setup()
        run_pair(spec, pair, modules[pair.backbone], register=register, log=log)

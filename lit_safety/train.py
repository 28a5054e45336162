"""Train one member on cached embeddings, log it to MLflow and register it.

    lit-safety train --method idbf --backbone ae-conv --seed 42 --data data/highway-demo

The run logs its whole configuration, per-epoch losses and validation metrics; the best epoch
by ``val/bal_acc`` is kept, scored on the test splits, saved as safetensors + JSON and
registered as a version of ``<method>-<backbone>``. If the tracking store cannot be reached,
the member is still trained and saved on disk, and the command says where.
"""

from __future__ import annotations

import inspect
import json
import logging
import math
import os
import uuid
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import lightning as L

from lit_safety.data.datamodule import SafetyDataModule
from lit_safety.errors import UnknownName
from lit_safety.help_text import parameter_help
from lit_safety.members import (
    RegistryUnavailable,
    check_reachable,
    create_version,
    experiment_id,
    provenance,
    registered_name,
    save_member,
    tracking_uri,
)
from lit_safety.methods import create_method, method_class, method_names
from lit_safety.train_config import DATA_KEYS, TrainConfig, hyperparameter_names

os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
for _name in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch.accelerators.cuda"):
    logging.getLogger(_name).setLevel(logging.WARNING)  # "GPU available: False" on every run


@dataclass
class TrainResult:
    model: L.LightningModule
    folder: Path
    metrics: dict
    run_id: str | None
    version: str | None


class KeepBest(L.Callback):
    """Keeps the best epoch's weights and validation metrics in memory: no checkpoint pickle."""

    def __init__(self, monitor: str, mode: str):
        self.monitor, self.sign = monitor, (1 if mode == "max" else -1)
        self.best, self.state, self.metrics = -math.inf, None, {}

    def on_validation_end(self, trainer, module) -> None:
        if trainer.sanity_checking or self.monitor not in trainer.callback_metrics:
            return
        value = self.sign * float(trainer.callback_metrics[self.monitor])
        if value > self.best:
            self.best = value
            self.state = {k: v.detach().clone() for k, v in module.state_dict().items()}
            self.metrics = {
                k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")
            }
            self.metrics["best_epoch"] = trainer.current_epoch


def build_model(cfg: TrainConfig, dm: SafetyDataModule):
    if cfg.backbone not in dm.embed_dims:
        raise UnknownName(
            f"the datamodule has no embeddings of backbone {cfg.backbone!r}; has "
            f"{sorted(dm.embed_dims)}"
        )
    hparams = dict(cfg.hparams)
    if "dt" in method_class(cfg.method).hyperparameter_names():
        hparams.setdefault("dt", dm.dt)  # the data's own frame period
    if getattr(dm, "control_bounds", None) is not None:
        hparams.setdefault("control_bounds", dm.control_bounds)  # the box the filter's QP will use
    model = create_method(
        cfg.method,
        backbone=cfg.backbone,
        embed_dim=dm.embed_dims[cfg.backbone],
        num_cameras=dm.camera_counts[cfg.backbone],
        control_dim=dm.control_dim,
        control_scale=dm.control_scale.tolist(),
        **hparams,
    )
    # per-dimension statistics of the training frames, kept in the member's state dict
    train = dm.splits["train"]
    if model.encoder.input_norm == "standard":  # gathered only where it is read
        frames = train.rows.flatten().unique()
        model.encoder.fit_input_stats(train.embeddings[cfg.backbone][frames])
    return model


def mlflow_logger(cfg: TrainConfig, name: str, dm: SafetyDataModule):
    """A run for this member (nested under ``parent_run_id`` if given), config logged."""
    from lightning.pytorch.loggers import MLFlowLogger

    check_reachable()
    experiment_id(cfg.experiment)
    parent = {"mlflow.parentRunId": cfg.parent_run_id} if cfg.parent_run_id else {}
    logger = MLFlowLogger(
        experiment_name=cfg.experiment,
        tracking_uri=tracking_uri(),
        run_name=cfg.run_name or f"{name}-s{cfg.seed}",
        tags={**parent, **cfg.tags},
    )
    config = {f"config.{k}": v for k, v in asdict(cfg).items() if k not in ("hparams", "tags")}
    logger.log_hyperparams(
        {**config, "config.data": dm.hparams.data, "dataset_hash": dm.dataset_hash, **provenance()}
    )
    return logger


def train_member(
    cfg: TrainConfig, datamodule: SafetyDataModule | None = None, callbacks=()
) -> TrainResult:
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    dm = datamodule or cfg.datamodule([cfg.backbone])
    dm.setup()
    model = build_model(cfg, dm)
    registry_error = None
    logger = None
    name = registered_name(cfg.method, cfg.backbone, model.hparams.head)
    if cfg.track or cfg.register:
        try:
            logger = mlflow_logger(cfg, name, dm)
        except RegistryUnavailable as e:
            registry_error = e
    keep = KeepBest(model.monitor, model.mode)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*does not have many workers.*")
        warnings.filterwarnings("ignore", ".*isn't set as a rank zero only.*")
        warnings.filterwarnings("ignore", ".*overridden `transfer_batch_to_device`.*")  # on purpose
        # torch 2.13 deprecates building a LeafSpec, which Lightning 2.6 does for every loader:
        # ignored here, not in the CLI, so the sweep's processes and library users are spared it
        warnings.filterwarnings("ignore", r".*isinstance\(treespec, LeafSpec\).*", FutureWarning)
        trainer = L.Trainer(
            max_epochs=cfg.max_epochs,
            deterministic=True,
            inference_mode=False,
            logger=logger or False,
            accelerator=cfg.accelerator,
            devices=1,
            callbacks=[keep, *callbacks],
            enable_checkpointing=False,
            enable_progress_bar=cfg.progress,
            enable_model_summary=False,
            log_every_n_steps=1,
            num_sanity_val_steps=0,
        )
        trainer.fit(model, datamodule=dm)
        if keep.state is not None:
            model.load_state_dict(keep.state)
        test = {}
        if dm.test_dataloader():
            trainer.test(model, datamodule=dm, verbose=False)
            test = {
                k: float(v)
                for k, v in trainer.callback_metrics.items()
                if k.split("/")[0] in ("test", "ood_test")
            }
    metrics = {**keep.metrics, **test}
    run_id = logger.run_id if logger else None
    folder = Path(cfg.out) / name / (run_id or f"s{cfg.seed}-{uuid.uuid4().hex[:8]}")
    save_member(model.cpu(), folder, split=dm.split_fingerprint())
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2))
    version = None
    if logger is not None:
        try:
            from lit_safety.filter.pyfunc import log_member_artifacts  # mlflow.pyfunc: only here

            log_member_artifacts(folder, run_id)
            if cfg.register:
                version = create_version(run_id, name, member_tags(cfg, model, dm, metrics))
        except Exception as e:  # the store went away during training
            registry_error = RegistryUnavailable(f"{tracking_uri()}: {e}")
    if registry_error is not None:
        raise RegistryUnavailable(
            f"{registry_error}. The trained member is saved at {folder} "
            f"({'model.safetensors'}, config.json); register it when the store is back."
        )
    return TrainResult(model, folder, metrics, run_id, version)


def member_tags(cfg: TrainConfig, model, dm: SafetyDataModule, metrics: dict) -> dict:
    """The version's tags: what it is, and the split it was trained on (``split_hash``)."""
    return {
        "method": cfg.method,
        "backbone": cfg.backbone,
        "seed": cfg.seed,
        "head": model.hparams.head,
        "hparams": json.dumps(cfg.hparams, sort_keys=True),
        **provenance(),
        "data": str(dm.hparams.data),
        "dataset_hash": dm.dataset_hash,
        "split_hash": dm.split_hash,
        "split": json.dumps(dm.split_fingerprint(), sort_keys=True),
        **cfg.tags,
        **{k: f"{v:.6g}" for k, v in metrics.items()},
    }


def method_hyperparameter_names() -> dict[str, frozenset[str]]:
    """Each registered method's hyper-parameter names, the data's keys left out."""
    return {name: frozenset(hyperparameter_names(name)) for name in method_names()}


def hyperparameter_groups() -> list[tuple[str, dict[str, tuple[object, str]]]]:
    """The method hyper-parameters grouped by the class that defines them, as
    [(title, {name: (type, help)})]: the ones every member shares first, then each method
    family's own; the help is the comment on the parameter's line (``help_text``).
    """
    users: dict[type, list[str]] = {}
    for name in method_names():
        for klass in method_class(name).__mro__:
            if "__init__" in vars(klass) and hasattr(klass, "init_parameters"):
                users.setdefault(klass, []).append(name)
    seen, groups = set(), []
    for klass in sorted(users, key=lambda k: len(k.__mro__)):  # bases before subclasses
        helps = parameter_help(klass.__init__)
        params = {}
        for p in inspect.signature(klass.__init__, eval_str=True).parameters.values():
            if p.default is p.empty or p.name in DATA_KEYS or p.name in seen or p.name == "self":
                continue
            seen.add(p.name)
            default = f" (unset: {p.default!r})"
            params[p.name] = (
                p.annotation,
                helps.get(p.name, f"a {klass.__name__} setting") + default,
            )
        if params:
            methods = ", ".join(sorted(users[klass]))
            groups.append((f"{klass.__name__} hyper-parameters (methods: {methods})", params))
    return groups

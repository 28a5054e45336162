"""One member's training config: its method and backbone, its seed and epochs, and the data.

Apart from ``train.py`` (Lightning, MLflow) so that the command line builds train's flags, and
``--help`` answers, without importing them; the methods load only where a config is checked.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from lit_safety.config import (
    DataConfig,
    require,
    require_accelerator,
    require_name,
    require_positive,
)
from lit_safety.errors import UnknownName
from lit_safety.methods import method_class, method_names

DATA_KEYS = {"backbone", "embed_dim", "num_cameras", "control_dim", "control_scale"}


def hyperparameter_names(method: str) -> set[str]:
    """A method's hyper-parameters: its keywords but the data's (read from its class)."""
    return method_class(method).hyperparameter_names() - DATA_KEYS


@dataclass(kw_only=True)
class TrainConfig(DataConfig):
    """One member: its method and backbone, its seed and epochs, and the data (``DataConfig``)."""

    method: str = "idbf"  # a registered method (lit-safety train --help lists them)
    backbone: str = "ae-conv"  # whose embedding store to train on
    seed: int = 42  # initial weights and batch order
    max_epochs: int = 15  # the best epoch on val/bal_acc is kept
    hparams: dict = field(default_factory=dict)  # the method's hyper-parameters
    experiment: str = "members"  # the MLflow experiment
    track: bool = True  # an MLflow run with metrics and the member's files
    register: bool = True  # and a registered model version
    parent_run_id: str | None = None  # a sweep's trial: the MLflow run it nests under
    run_name: str | None = None  # the MLflow run's name (default: MLflow's)
    out: str = "mlruns/members"  # where member files are kept
    progress: bool = True  # a progress bar
    tags: dict = field(default_factory=dict)  # set on the run and the registered version
    accelerator: str = "cpu"  # cpu, gpu, mps or auto; one device (CUDA_VISIBLE_DEVICES picks it)

    @classmethod
    def from_dict(cls, raw: dict, source: str = "config") -> TrainConfig:
        """Top-level keys are config fields; any other key must be a method hyper-parameter."""
        own = {f.name for f in fields(cls)}
        method = raw.get("method", cls.method)
        if method not in method_names():
            raise UnknownName(f"{source}: unknown method {method!r}; known: {method_names()}")
        allowed = hyperparameter_names(method)
        hparams = dict(raw.get("hparams", {}))
        out = {}
        for k, v in raw.items():
            if k in own and k != "hparams":
                out[k] = v
            elif k in allowed:
                hparams[k] = v
            elif k != "hparams":
                raise UnknownName(
                    f"{source}: unknown key {k!r}; config keys: {sorted(own)}, "
                    f"{method} hyper-parameters: {sorted(allowed)}"
                )
        bad = sorted(set(hparams) - allowed)
        if bad:
            raise UnknownName(
                f"{source}: unknown hyper-parameter(s) {bad} for {method}; known: {sorted(allowed)}"
            )
        cfg = cls(**out, hparams=hparams)
        cfg.check(source)
        return cfg

    def check(self, source: str = "config") -> None:
        """Ranges and names, before any data is read: an untrained member is never registered."""
        self.check_data(source)
        require(
            self.method in method_names(),
            source,
            "method",
            f"a registered method ({', '.join(method_names())})",
            self.method,
        )
        require_positive(source, {"max_epochs": self.max_epochs})
        require_name(source, "backbone", self.backbone)
        require_accelerator(source, self.accelerator)
        widths = {
            k: self.hparams[k]
            for k in ("latent", "camera_hidden", "state_hidden")
            if k in self.hparams
        }
        widths.update({f"hidden[{i}]": w for i, w in enumerate(self.hparams.get("hidden") or [])})
        require_positive(source, widths)
        if "lr" in self.hparams:
            require_positive(source, {"lr": self.hparams["lr"]}, 1e-12)

"""Members and ensembles as MLflow models: ``mlflow.pyfunc.load_model`` and ``mlflow models serve``.

Logged with MLflow's models-from-code: the model's code is ``pyfunc_entry.py`` (a copy of it
travels in the model folder), its weights are the member's or the ensemble's own safetensors and
JSON files (``artifacts``). Nothing is cloudpickled, but loading a pyfunc model *runs* that code
file: serve only models you trust. ``members.load_member`` and ``artifact.load_bundle`` read the
same files and run no code.

Input, as named tensors (``{"inputs": {...}}`` when served):
  ``embeddings/<backbone>`` [B, T, cameras, width] float32, one per backbone the members read;
  ``controls`` [B, T, m] float32, the window's controls (the last row is u_ref's slot, not read);
  ``u_ref`` [B, m] float64.
Output: ``u`` [B, m], ``intervened`` [B], ``status`` [B], ``B`` [B, N] (each member's barrier at
the last frame; NaN for a member without one).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch
from mlflow.pyfunc import PythonModel

from lit_safety.ensembles.artifact import FittedEnsemble, load_bundle
from lit_safety.members import client, load_member_dir

PREFIX = "embeddings/"
ENTRY = Path(__file__).with_name("pyfunc_entry.py")
# "Validating input example against model signature" at every save: 116 lines of the demo's log.
# (MLflow's advice to add type hints to ``predict`` stays: it sets its own filter around it, once
# a process, and the signature is given whole anyway.)
logging.getLogger("mlflow.pyfunc").setLevel(logging.WARNING)


def load_artifact(artifacts: dict):
    """The FittedEnsemble of a model's artifacts: an ensemble folder, or one member's."""
    if "ensemble" in artifacts:
        return load_bundle(artifacts["ensemble"])
    return FittedEnsemble.of_member(load_member_dir(artifacts["member"]))


class FilterModel(PythonModel):
    """The safety filter of a member or an ensemble, behind MLflow's pyfunc interface."""

    def load_context(self, context) -> None:
        self.ensemble = load_artifact(context.artifacts)
        self.filter = self.ensemble.safety_filter()

    def predict(self, context, model_input, params=None) -> dict:
        embeddings = {
            k[len(PREFIX) :]: torch.as_tensor(np.asarray(v), dtype=torch.float32)
            for k, v in model_input.items()
            if k.startswith(PREFIX)
        }
        batch = {
            "embeddings": embeddings,
            "controls": torch.as_tensor(np.asarray(model_input["controls"]), dtype=torch.float32),
        }
        r = self.filter(batch, np.asarray(model_input["u_ref"], float))
        return {
            "u": r.u,
            "intervened": r.intervened,
            "status": np.array(r.status),
            "B": r.barrier.T.astype(float),
        }


def example_input(
    backbones: dict[str, tuple[int, int]], control_dim: int = 2, window: int = 5, batch: int = 1
) -> dict:
    """A small input of the model's shapes, with a fixed seed (the signature and the example).
    One row: MLflow writes the example as JSON, 40-55 ms a row for the demo's two backbones.
    """
    rng = np.random.default_rng(0)
    out = {
        f"{PREFIX}{name}": rng.normal(size=(batch, window, c, d)).astype(np.float32)
        for name, (c, d) in backbones.items()
    }
    out["controls"] = rng.normal(size=(batch, window, control_dim)).astype(np.float32) * 0.1
    out["u_ref"] = np.zeros((batch, control_dim))
    return out


def signature(backbones: dict[str, tuple[int, int]], control_dim: int, members: int):
    from mlflow.models.signature import ModelSignature
    from mlflow.types.schema import Schema, TensorSpec

    inputs = [
        TensorSpec(np.dtype(np.float32), (-1, -1, c, d), f"{PREFIX}{name}")
        for name, (c, d) in backbones.items()
    ]
    inputs += [
        TensorSpec(np.dtype(np.float32), (-1, -1, control_dim), "controls"),
        TensorSpec(np.dtype(np.float64), (-1, control_dim), "u_ref"),
    ]
    outputs = [
        TensorSpec(np.dtype(np.float64), (-1, control_dim), "u"),
        TensorSpec(np.dtype(bool), (-1,), "intervened"),
        TensorSpec(np.dtype(str), (-1,), "status"),
        TensorSpec(np.dtype(np.float64), (-1, members), "B"),
    ]
    return ModelSignature(Schema(inputs), Schema(outputs))


def requirements() -> list[str]:
    """What the model's code imports; lit_safety itself must be installed where it is served
    (``mlflow models serve --env-manager local`` from the project's venv).
    """
    import mlflow
    import safetensors

    return [
        f"torch=={torch.__version__.split('+')[0]}",
        f"mlflow=={mlflow.__version__}",
        f"safetensors=={safetensors.__version__}",
        f"numpy=={np.__version__}",
    ]


def save_model(path: str | Path, artifacts: dict[str, str], ensemble) -> Path:
    """An MLflow model folder at ``path`` for ``ensemble`` (a FittedEnsemble) whose files are
    ``artifacts`` (``{"ensemble": folder}`` or ``{"member": folder}``).
    """
    import mlflow

    control_dim = ensemble.models[0].hparams.control_dim
    with tempfile.TemporaryDirectory() as tmp:  # MLflow keeps each folder's name: make it the key
        staged = {k: shutil.copytree(v, Path(tmp) / k) for k, v in artifacts.items()}
        mlflow.pyfunc.save_model(
            str(path),
            python_model=str(ENTRY),
            artifacts={k: str(v) for k, v in staged.items()},
            signature=signature(ensemble.backbones, control_dim, len(ensemble.models)),
            input_example=example_input(ensemble.backbones, control_dim),
            pip_requirements=requirements(),
        )
    return Path(path)


def log_model(run_id: str, artifact_path: str, artifacts: dict[str, str], ensemble) -> None:
    """``save_model`` into a temporary folder, then upload it as the run's ``artifact_path``."""
    import mlflow

    tmp = Path(tempfile.mkdtemp(prefix="lit-safety-model-"))
    try:
        save_model(tmp / "model", artifacts, ensemble)
        with mlflow.start_run(run_id=run_id, nested=True):
            mlflow.log_artifacts(str(tmp / "model"), artifact_path=artifact_path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def log_member_artifacts(folder: Path, run_id: str, model=None) -> None:
    """The run's ``member`` artifact: an MLflow model holding the member's files, served as an
    ensemble of one. Here, above the member registry, so that ``members`` imports no filter.
    """
    client()
    model = load_member_dir(folder) if model is None else model
    log_model(run_id, "member", {"member": str(folder)}, FittedEnsemble.of_member(model))

"""Fitted ensembles in the MLflow registry: one registered model ``ensemble-<spec>`` per ensemble
spec, one alias per ensemble (``<aggregation>-<methods>-<backbones>``, as Table 1's rows).

Each version is an MLflow model (``filter/pyfunc.py``) whose files are the ensemble's folder
(``artifact.py``), so ``mlflow.pyfunc.load_model("models:/ensemble-demo@uniform-idbf-ae-conv")``
filters a batch, and ``load_ensemble`` rebuilds it without running any code. A version is made
only when the ensemble changed: the same members, aggregator and parameters keep their version.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path

from lit_safety.aggregators import create_aggregator
from lit_safety.ensembles.artifact import FittedEnsemble, load_bundle
from lit_safety.errors import ConfigError
from lit_safety.members import client, create_version, download_version, load_member

ENSEMBLE_IN_MODEL = "artifacts/ensemble"  # where an ensemble's MLflow model keeps its folder


def ensemble_name(spec_name: str) -> str:
    return f"ensemble-{spec_name}"


def row_alias(aggregation: str, methods: list[str] | tuple[str, ...], backbones) -> str:
    """An MLflow alias (letters, digits, _ and -): ``majority-sablas_idbf-ae-conv_random-vit``."""
    return f"{aggregation}-{'_'.join(m.lower() for m in methods)}-{'_'.join(backbones)}"


def content_hash(fitted: FittedEnsemble) -> str:
    config = {k: v for k, v in fitted.config().items() if k != "info"}
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


def register_ensemble(
    fitted: FittedEnsemble, name: str, alias: str, run_id: str
) -> tuple[str, bool]:
    """Register ``fitted`` as a version of ``name`` with ``alias``: (version, whether it is new)."""
    from lit_safety.filter.pyfunc import log_model

    c = client()
    digest = content_hash(fitted)
    if c.search_registered_models(f"name = '{name}'", max_results=1):
        current = c.get_registered_model(name).aliases.get(alias)
        if current and c.get_model_version(name, current).tags.get("content_hash") == digest:
            return str(current), False
    artifact = f"ensembles/{alias}-{digest}"  # a version's files are never overwritten by the next
    with tempfile.TemporaryDirectory() as tmp:
        folder = fitted.save(Path(tmp) / "ensemble")
        log_model(run_id, artifact, {"ensemble": str(folder)}, fitted)
    tags = {
        "kind": "ensemble",
        "aggregation": fitted.aggregation,
        "content_hash": digest,
        "members": ",".join(fitted.keys)[:5000],
        **{k: f"{v:.6g}" if isinstance(v, float) else str(v) for k, v in fitted.info.items()},
    }
    version = create_version(run_id, name, tags, artifact=artifact, model_tags={"kind": "ensemble"})
    c.set_registered_model_alias(name, alias, version)
    return version, True


def ensemble_from_registry(
    members: list[str], aggregation: str = "uniform", **params
) -> FittedEnsemble:
    """An ensemble of registered members named ``name:version`` or ``name@alias``, e.g.
    ``ensemble_from_registry(["idbf-ae-conv@demo-1", "sablas-ae-conv:3"], "majority")``;
    ``params``: the aggregator's (``weights=[...]`` for ``weighted``, the roles for ``consensus``,
    whose member keys are ``name:version``).
    """
    models, refs = [], []
    for ref in members:
        name, sep, alias = ref.partition("@")
        if not sep:
            name, sep, version = ref.rpartition(":")
            if not sep or not version.isdigit():
                raise ConfigError(f"member {ref!r}: expected name:version or name@alias")
        model, mv = load_member(name, alias=alias) if alias else load_member(name, version=version)
        models.append(model)
        refs.append({"name": mv.name, "version": str(mv.version)})
    return FittedEnsemble(create_aggregator(aggregation, **params), models, refs)


def load_ensemble(name: str, alias: str | None = None, version: str | int | None = None):
    """A registered ensemble by alias or version: (FittedEnsemble, ModelVersion); runs no code."""
    path, mv = download_version(name, version, alias)
    return load_bundle(path / ENSEMBLE_IN_MODEL), mv

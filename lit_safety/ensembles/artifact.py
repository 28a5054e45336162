"""A fitted ensemble as a folder that loads anywhere: what ``lit-safety ensembles`` registers.

    ensemble.json   format, aggregator and what it learned (``Aggregator.params``: weights, the
                    consensus roles with their val accuracies), the members' registry references
                    (name, version), the QP's box and metric, and the ensemble's val scores
    members/<i>/    each member's own model.safetensors and config.json

The members' files travel inside the folder, so it loads without the registry that made it.
``load_bundle`` reads safetensors and JSON only: no code from the folder runs.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from lit_safety.aggregators import create_aggregator
from lit_safety.aggregators.base import Aggregator
from lit_safety.errors import ConfigError
from lit_safety.filter.safety_filter import SafetyFilter
from lit_safety.members import load_member_dir, read_format_json, save_member

BUNDLE_FORMAT = 1
BUNDLE_FILE = "ensemble.json"


@dataclass
class FittedEnsemble:
    """Members, the aggregator fitted on their validation outputs, and the QP's box.

    ``refs``: each member's registry reference ``{"name", "version"}`` (its key in the
    aggregator's parameters is ``name:version``); ``bounds``: [lo, hi] of the controls.
    """

    aggregator: Aggregator
    models: list
    refs: list[dict]
    bounds: list[list[float]] | None = None
    metric: str = "box"
    fallback: str = "brake"
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        if len(self.refs) != len(self.models):
            raise ValueError(f"{len(self.refs)} references for {len(self.models)} members")
        if self.bounds is None:  # the box the members were trained for, when they agree on one
            boxes = {json.dumps(m.hparams.get("control_bounds")) for m in self.models}
            if len(boxes) == 1:
                self.bounds = json.loads(boxes.pop())

    @classmethod
    def of_member(cls, model) -> FittedEnsemble:
        """One member as an ensemble of one (its MLflow model filters through the same code)."""
        return cls(create_aggregator("uniform"), [model], [{"name": "member", "version": "0"}])

    @property
    def keys(self) -> list[str]:
        return [f"{r['name']}:{r['version']}" for r in self.refs]

    @property
    def aggregation(self) -> str:
        return self.aggregator.registered_name

    @property
    def backbones(self) -> dict[str, tuple[int, int]]:
        """{backbone: (cameras, width)} of the embeddings the members read."""
        return {
            m.hparams.backbone: (m.hparams.num_cameras, m.hparams.embed_dim) for m in self.models
        }

    def safety_filter(self, solver: str = "auto", **overrides):
        """The ``SafetyFilter`` of this ensemble; ``overrides``: metric, fallback or bounds."""
        bounds = overrides.pop("bounds", self.bounds)
        if bounds is None:
            raise ConfigError("the ensemble records no control box: give bounds=[lo, hi]")
        settings = {"metric": self.metric, "fallback": self.fallback, **overrides}
        return SafetyFilter(
            self.models, bounds, self.aggregator, solver, keys=self.keys, **settings
        )

    def config(self) -> dict:
        return {
            "format": BUNDLE_FORMAT,
            "aggregator": self.aggregation,
            "params": self.aggregator.params(),
            "members": self.refs,
            "bounds": self.bounds,
            "metric": self.metric,
            "fallback": self.fallback,
            "info": self.info,
        }

    def save(self, folder: str | os.PathLike) -> Path:
        """Write the folder atomically: a half-written ensemble never replaces a whole one."""
        folder = Path(folder)
        tmp = folder.with_name(folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        for i, model in enumerate(self.models):
            save_member(model, tmp / "members" / str(i))
        (tmp / BUNDLE_FILE).write_text(json.dumps(self.config(), indent=2, sort_keys=True))
        shutil.rmtree(folder, ignore_errors=True)
        os.replace(tmp, folder)
        return folder


def load_bundle(folder: str | os.PathLike) -> FittedEnsemble:
    """A saved ensemble, rebuilt from its JSON and safetensors files."""
    folder = Path(folder)
    config = read_format_json(folder / BUNDLE_FILE, "ensemble", BUNDLE_FORMAT)
    models = [load_member_dir(folder / "members" / str(i)) for i in range(len(config["members"]))]
    aggregator = create_aggregator(config["aggregator"], **config["params"])
    return FittedEnsemble(
        aggregator,
        models,
        config["members"],
        config["bounds"],
        config["metric"],
        config["fallback"],
        config.get("info", {}),
    )

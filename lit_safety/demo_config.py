"""The demo's one config: how much to collect, which spec files to run, and the data settings
(``DataConfig``). Apart from the stage graph (``demo.py``) so that the two read top to bottom.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lit_safety.config import DataConfig, require, require_positive
from lit_safety.data.simulator import IND_TYPES, OOD_TYPES


@dataclass(kw_only=True)
class DemoConfig(DataConfig):
    """The staged study: how much to collect, which spec files to run (and ``DataConfig``)."""

    # per IND scenario type. Test and OOD episodes cost collection and embedding, not training.
    # 24 train episodes left the state accuracy 7 points short; with 8 val episodes, picking the
    # best of 50 members on val chose one 4.5 points below the best pool on test (docs). 72, not
    # 48: the members gain about 3 points of test action accuracy per doubling of the training
    # scenes (experiments/data_limit.md)
    train_episodes: int = 72
    val_episodes: int = 16  # per IND scenario type
    test_episodes: int = 40  # per IND scenario type
    ood_episodes: int = 20  # per OOD scenario type
    seconds: float = 8.0  # each episode's length
    view_size: int = 64  # camera view, pixels a side
    # highway-env scenario types to collect (the towns); ood_towns among them are held out
    scenario_types: list[str] = field(
        default_factory=lambda: [
            "highway",
            "merge",
            "roundabout",
            "intersection",
            "two-way",
            "exit",
        ]
    )
    ood_towns: list[str] = field(default_factory=lambda: ["two-way", "exit"])
    pretrain_frames: int = 1200  # frames sampled to pre-train ae-conv
    pretrain_epochs: int = 5  # its passes over them
    pretrain_objects_weight: float = 1.0  # ae-conv also regresses the label files' objects
    backbones: list[str] = field(default_factory=lambda: ["ae-conv", "random-vit"])  # to embed
    sweep: str = "sweeps/demo.yaml"  # the sweep that grows the pools
    ensembles: str = "sweeps/ensembles-demo.yaml"  # the ensemble spec: Tables 1 and 2
    closed_loop: str = "sweeps/closed-loop-demo.yaml"  # the closed-loop spec
    reference_epochs: int = 40  # epochs of the ground-truth reference members (object lines)
    reports: str = "reports"  # where the report is written (reports/<spec name>/)
    workers: int = 2  # processes for collection, embedding and the closed loop

    def check(self, source: str = "demo") -> None:
        """Counts in range, scenario types known and held-out towns among
        them, spec files present.
        """
        self.check_data(source)
        require_positive(
            source,
            {
                "train_episodes": self.train_episodes,
                "val_episodes": self.val_episodes,
                "test_episodes": self.test_episodes,
                "workers": self.workers,
                "view_size": self.view_size,
                "pretrain_frames": self.pretrain_frames,
                "pretrain_epochs": self.pretrain_epochs,
                "reference_epochs": self.reference_epochs,
            },
        )
        require_positive(
            source,
            {
                "ood_episodes": self.ood_episodes,
                "pretrain_objects_weight": self.pretrain_objects_weight,
            },
            0,
        )
        require_positive(source, {"seconds": self.seconds}, 0.2)
        known = (*IND_TYPES, *OOD_TYPES)
        bad = [t for t in self.scenario_types if t not in known]
        require(not bad, source, "scenario_types", f"names among {', '.join(known)}", bad)
        stray = [t for t in self.ood_towns if t not in self.scenario_types]
        require(not stray, source, "ood_towns", "scenario types of the demo", stray)
        for name in ("sweep", "ensembles", "closed_loop"):
            path = getattr(self, name)
            require(Path(path).is_file(), source, name, "an existing spec file", path)

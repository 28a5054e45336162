"""Which epoch a CBF member keeps: the best val mean of state and action balanced accuracy (the
platform's ``val/bal_acc``), or the best val action accuracy alone? One training per seed keeps
both epochs, so the two are paired on the same run and the same IND test frames.

    python experiments/kept_epoch.py --backbones ae-conv,random-vit --methods idbf,sablas \
        --seeds 0,1,2 --out experiments/results/kept_epoch.json

DH and dh-polytope score actions only, so their ``val/bal_acc`` is already the action's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

import lit_safety.train as train
from lit_safety.stats import Resamples, balanced_accuracy, paired_balanced
from lit_safety.sweep.spec import load_spec

sys.path.insert(0, str(Path(__file__).parent))
from member_recipe import BASE, decisions  # noqa: E402

RECIPE = {**BASE, "fusion": "concat", "input_norm": "standard", "state_hidden": 128}
ACTION = "val/action_bal_acc"


class KeepBoth(train.KeepBest):
    """``KeepBest`` on ``val/bal_acc``, and beside it the epoch of the best val action accuracy."""

    last: KeepBoth | None = None

    def __init__(self, monitor: str, mode: str):
        super().__init__(monitor, mode)
        self.action_best, self.action_state, self.action_epoch = -math.inf, None, None
        KeepBoth.last = self

    def on_validation_end(self, trainer, module) -> None:
        super().on_validation_end(trainer, module)
        if trainer.sanity_checking or ACTION not in trainer.callback_metrics:
            return
        value = float(trainer.callback_metrics[ACTION])
        if value > self.action_best:
            self.action_best, self.action_epoch = value, trainer.current_epoch
            self.action_state = {k: v.detach().clone() for k, v in module.state_dict().items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spec", default="sweeps/demo.yaml")
    p.add_argument("--backbones", default="ae-conv,random-vit")
    p.add_argument("--methods", default="idbf,sablas")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--out", default="experiments/results/kept_epoch.json")
    args = p.parse_args()
    torch.set_num_threads(2)
    train.KeepBest = KeepBoth  # train_member builds its callback from the module's name
    spec = load_spec(args.spec)
    rows = []
    for backbone in args.backbones.split(","):
        dm = spec.datamodule([backbone])
        dm.setup()
        scenario_of_segment = dm.segments.scenario.to_numpy()
        resamples = None
        for method in args.methods.split(","):
            for seed in map(int, args.seeds.split(",")):
                cfg = train.TrainConfig(
                    method=method,
                    backbone=backbone,
                    seed=seed,
                    max_epochs=spec.max_epochs,
                    hparams=dict(RECIPE),
                    track=False,
                    register=False,
                    progress=False,
                    out="/tmp/kept_epoch",
                    **spec.data_fields(),
                )
                model = train.train_member(cfg, dm).model.eval()
                keep = KeepBoth.last
                mean_test, safe, out = decisions(model, dm)
                mean_val, val_safe, _ = decisions(model, dm, "val")
                model.load_state_dict(keep.action_state)
                action_test, _, _ = decisions(model, dm)
                action_val, _, _ = decisions(model, dm, "val")
                if resamples is None:
                    clusters = scenario_of_segment[out.segment.numpy()]
                    resamples = Resamples.draw(clusters, 2000, seed=0)
                c = paired_balanced(resamples, action_test, mean_test, safe)
                row = {
                    "backbone": backbone,
                    "method": method,
                    "seed": seed,
                    "epoch_mean": keep.metrics.get("best_epoch"),
                    "epoch_action": keep.action_epoch,
                    "val_mean": balanced_accuracy(mean_val, val_safe),
                    "val_action": balanced_accuracy(action_val, val_safe),
                    "test_mean": balanced_accuracy(mean_test, safe),
                    "test_action": balanced_accuracy(action_test, safe),
                    "delta": c.delta,
                    "ci": c.ci,
                }
                rows.append(row)
                print(json.dumps(row, default=float), flush=True)
    deltas = [r["delta"] for r in rows]
    print(f"mean Δ (action epoch − mean epoch): {np.mean(deltas):+.4f} over {len(rows)} members")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()

"""Why the members underfit their embeddings: train members under recipe variants on the same
splits, and compare each with the current recipe and the probes, paired by scenario.

    python experiments/member_recipe.py --variants base,concat --methods dh,idbf --seeds 0,1

Prints, per (method, variant), IND test balanced action accuracy on the control-matched frames
(mean over seeds) and the paired difference against ``base`` with its 95 % interval, frames of
each seed's member pooled by averaging decisions' correctness (one clustered resample per seed,
the same draws for every variant). Writes ``experiments/results/member_recipe.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from lit_safety.ensembles.baselines import baseline_outputs, probe_name
from lit_safety.outputs import labels, member_decisions, member_outputs
from lit_safety.stats import Resamples, balanced_accuracy, paired_balanced
from lit_safety.sweep.spec import load_spec
from lit_safety.train import TrainConfig, train_member

# the demo sweep's fixed settings and the middle of its search space: the "current" member
BASE = {
    "camera_hidden": 64,
    "unsafe_weight": 1.0,
    "lr": 1.3e-3,
    "weight_decay": 1e-4,
    "eps": 0.1,
    "latent": 32,
}
TOKENS = {  # a variant is tokens joined by "+": "concat+standard+e40"
    "base": {},
    "concat": {"fusion": "concat"},
    "standard": {"input_norm": "standard"},
}
DATA_TOKENS = {  # the datamodule's
    "s1": {"train_stride": 1},
    "s2": {"train_stride": 2},
    "all": {"train_actions": "all"},
}
PREFIXES = {
    "sh": "state_hidden",
    "ch": "camera_hidden",
    "l": "latent",
    "lr": "lr",
    "wd": "weight_decay",
    "eps": "eps",
    "dh": "dynamics_hidden",
    "uw": "unsafe_weight",
    "do": "dropout",
    "ema": "ema",
    "dyn": "dynamics_weight",
    "dw": "derivative_weight",
    "ed": "eps_deriv",
    "alpha": "alpha",
}


def parse_variant(variant: str) -> tuple[dict, int]:
    """(hyper-parameter overrides, epochs) of a variant such as ``concat+standard+e40+sh128``."""
    overrides, epochs = {}, 15
    for token in variant.split("+"):
        if token in TOKENS:
            overrides.update(TOKENS[token])
        elif token in DATA_TOKENS:
            overrides.update(DATA_TOKENS[token])
        elif token.startswith("fr") and token[2:].replace(".", "", 1).isdigit():
            overrides["train_fraction"] = float(token[2:])
        elif token[0] == "e" and token[1:].isdigit():
            epochs = int(token[1:])
        else:
            prefix = next(
                (p for p in sorted(PREFIXES, key=len, reverse=True) if token.startswith(p)), None
            )
            if prefix is None:
                raise SystemExit(f"unknown variant token {token!r}")
            value = float(token[len(prefix) :])
            overrides[PREFIXES[prefix]] = (
                int(value) if value.is_integer() and prefix in ("sh", "ch", "l", "dh") else value
            )
    return overrides, epochs


def train_subset(dm, fraction: float, seed: int):
    """A copy of ``dm`` whose training split keeps a seeded share of its scenarios; val, test
    and the control-matched frames stay as they are, so the scores pair with the full split's.
    """
    import copy

    train = dm.splits["train"]
    names = np.unique(train.scenario_names)
    rng = np.random.default_rng(seed)
    chosen = rng.choice(names, max(1, round(fraction * len(names))), replace=False)
    sub = copy.copy(dm)
    sub.splits = {**dm.splits, "train": train.subset(np.isin(train.scenario_names, chosen))}
    return sub


def decisions(model, dm, split="test"):
    out = member_outputs(model, dm.loader(split), "m")
    return member_decisions(out, "action")[0][0].numpy(), labels(out, "action").numpy(), out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--spec", default="sweeps/demo.yaml", help="the sweep whose data and splits to use"
    )
    p.add_argument("--backbone", default="ae-conv")
    p.add_argument("--methods", default="dh,idbf")
    p.add_argument("--variants", default="base,concat")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--baseline", default="base", help="the variant every other is paired against")
    p.add_argument("--out", default="experiments/results/member_recipe.json")
    args = p.parse_args()
    torch.set_num_threads(2)
    spec = load_spec(args.spec)
    dm = spec.datamodule([args.backbone])
    dm.setup()
    modules = {"{}": dm}
    seg_scenario = dm.segments.scenario.to_numpy()
    results, rows = {}, []
    probes = {}
    for kind in ("linear-probe", "gbm-probe"):
        o = baseline_outputs(dm, ["test"], name=probe_name(kind, args.backbone))["test"]
        probes[kind] = member_decisions(o, "action")[0][0].numpy()
        safe = labels(o, "action").numpy()
        clusters = seg_scenario[o.segment.numpy()]
    r = Resamples.draw(clusters, 2000, seed=0)
    for kind, dec in probes.items():
        print(f"{kind:>28}: {balanced_accuracy(dec, safe):.3f}", flush=True)
    for method in args.methods.split(","):
        for variant in args.variants.split(","):
            overrides, epochs = parse_variant(variant)
            data = {
                k: overrides.pop(k)
                for k in list(overrides)
                if k in ("train_stride", "train_actions", "train_fraction")
            }
            key = json.dumps(data, sort_keys=True)
            if key not in modules:
                every = data.get("train_actions") == "all"
                modules[key] = spec.datamodule(
                    [args.backbone],
                    **{
                        k: v
                        for k, v in data.items()
                        if k not in ("train_actions", "train_fraction")
                    },
                )
                modules[key].setup()
                if every:  # the action loss on every training frame; scores stay on matched ones
                    modules[key].splits["train"].action_scored[:] = True
            vdm = modules[key]
            accs, decs, val_accs = [], [], []
            t0 = time.perf_counter()
            for seed in map(int, args.seeds.split(",")):
                cfg = TrainConfig(
                    method=method,
                    backbone=args.backbone,
                    seed=seed,
                    max_epochs=epochs,
                    hparams={**BASE, **overrides},
                    track=False,
                    register=False,
                    progress=False,
                    out="/tmp/member_recipe",
                    **{
                        **spec.data_fields(),
                        **{
                            k: v
                            for k, v in data.items()
                            if k not in ("train_actions", "train_fraction")
                        },
                    },
                )
                sdm = (
                    vdm
                    if "train_fraction" not in data
                    else train_subset(vdm, data["train_fraction"], seed)
                )
                model = train_member(cfg, sdm).model.eval()
                dec, s, _ = decisions(model, vdm)
                assert np.array_equal(s, safe)
                accs.append(balanced_accuracy(dec, safe))
                val_dec, val_safe, _ = decisions(model, vdm, "val")
                val_accs.append(balanced_accuracy(val_dec, val_safe))
                decs.append(dec)
            results[(method, variant)] = decs
            row = {
                "method": method,
                "variant": variant,
                "epochs": epochs,
                "overrides": overrides,
                "test_bal": float(np.mean(accs)),
                "per_seed": accs,
                "val_bal": float(np.mean(val_accs)),
                "val_per_seed": val_accs,
                "seconds_per_member": (time.perf_counter() - t0) / len(accs),
            }
            base = results.get((method, args.baseline))
            if base is not None and variant != args.baseline:
                cs = [paired_balanced(r, d, b, safe) for d, b in zip(decs, base, strict=True)]
                row["vs_base"] = [(c.delta, c.ci) for c in cs]
            lin = [paired_balanced(r, d, probes["linear-probe"], safe) for d in decs]
            row["vs_linear_probe"] = [(c.delta, c.ci) for c in lin]
            rows.append(row)
            print(json.dumps(row, default=float), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(
        json.dumps(
            {"probes": {k: balanced_accuracy(v, safe) for k, v in probes.items()}, "rows": rows},
            indent=1,
            default=float,
        )
    )


if __name__ == "__main__":
    main()

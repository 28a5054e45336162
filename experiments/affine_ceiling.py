"""How much of the gradient-boosting probe a control-affine verdict can reach.

Every iDBF, SABLAS and DH member calls an action safe where one constraint a(x)·u + b(x) >= 0
holds: affine in u. The gradient-boosting probe is free in u. This fits, on the same frozen
embeddings (principal components per camera, fitted on train) and the same training frames as
the report's probes, learners that differ only in how u may enter:

- ``linear``: logistic regression on [x, u] (the report's linear probe: affine in u, constant a);
- ``linear-affine``: logistic regression on [x, u, x ⊗ u] (affine in u, a(x) linear in x);
- ``mlp-affine``: an MLP giving a(x) and b(x), verdict a(x)·u + b(x) >= 0 (the members' form);
- ``mlp-polytope``: the same with two rows, min_k a_k(x)·u + b_k(x) >= 0 (dh-polytope's form);
- ``mlp-free``: an MLP on [x, u], no form imposed;
- ``gbm``: the report's gradient-boosting probe (16 components per camera, free in u).

    python experiments/affine_ceiling.py --backbones ae-conv,random-vit --seeds 0,1,2

Prints IND test balanced action accuracy on the control-matched frames and each learner's
paired difference against the linear probe, resampled by scenario (2,000 resamples). The MLPs
stop early on val's balanced accuracy. Writes ``experiments/results/affine_ceiling.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from lit_safety.ensembles.baselines import (
    LEARNER,
    LINEAR,
    PROBE_COMPONENTS,
    ProbeFeatures,
    baseline_outputs,
    probe_name,
    training_frames,
)
from lit_safety.outputs import labels, member_decisions
from lit_safety.stats import Resamples, accuracy_intervals, balanced_accuracy, paired_balanced
from lit_safety.sweep.spec import load_spec


def scored_decisions(ds, verdict: np.ndarray) -> np.ndarray:
    """[S, T-1] decisions on a split's segments from a per-frame verdict."""
    return verdict[ds.rows.numpy()[:, :-1]]


class ControlAffine(nn.Module):
    """f(x, u) = min_k a_k(x)·u + b_k(x) (``rows`` >= 1), or an MLP of [x, u] (``rows`` = 0)."""

    def __init__(self, features: int, controls: int, rows: int, hidden: int = 256):
        super().__init__()
        self.rows, self.controls = rows, controls
        width_in = features + (controls if rows == 0 else 0)
        width_out = 1 if rows == 0 else rows * (controls + 1)
        self.net = nn.Sequential(
            nn.Linear(width_in, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, width_out),
        )

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if self.rows == 0:
            return self.net(torch.cat([x, u], 1))[:, 0]
        ab = self.net(x).view(len(x), self.rows, self.controls + 1)
        return (ab[..., :-1] * u[:, None]).sum(-1).add(ab[..., -1]).min(1).values


def fit_mlp(x, u, y, val, rows: int, seed: int, epochs: int = 150, patience: int = 20):
    """Adam on the class-balanced logistic loss; the epoch with the best val balanced accuracy."""
    torch.manual_seed(seed)
    model = ControlAffine(x.shape[1], u.shape[1], rows)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    target = torch.tensor(y, dtype=torch.float32)
    weight = torch.where(target > 0, 0.5 / target.mean(), 0.5 / (1 - target.mean()))
    xv, uv, yv = val
    g = torch.Generator().manual_seed(seed)
    best, best_state, stale = -1.0, None, 0
    for _ in range(epochs):
        model.train()
        for idx in torch.randperm(len(x), generator=g).split(256):
            loss = nn.functional.binary_cross_entropy_with_logits(
                model(x[idx], u[idx]), target[idx], weight[idx]
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            score = balanced_accuracy((model(xv, uv) >= 0).numpy(), yv)
        if score > best:
            best, stale = score, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            stale += 1
            if stale >= patience:
                break
    model.load_state_dict(best_state)
    model.eval()
    return model, best


def logistic(X, y, seed: int, C: float = 0.1):
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    model = make_pipeline(
        StandardScaler(),
        LogisticRegression(**{**LINEAR, "C": C, "max_iter": 3000}, random_state=seed),
    )
    return model.fit(X, y)


class Design:
    """One backbone's inputs per frame: the probe's components (standardised on train for the
    MLPs), u_t, their interactions, and the action frames of each split.
    """

    def __init__(self, spec, backbone: str):
        self.dm = dm = spec.datamodule([backbone])
        dm.setup()
        self.backbone = backbone
        X = ProbeFeatures(dm, backbone, PROBE_COMPONENTS["linear-probe"])(dm)
        self.x, self.u = X[:, :-2], X[:, -2:]
        self.x_gbm = ProbeFeatures(dm, backbone, PROBE_COMPONENTS["gbm-probe"])(dm)[:, :-2]
        self.train = training_frames(dm.splits["train"], "action")
        rows_val, y_val = training_frames(dm.splits["val"], "action")
        mean, std = self.x[self.train[0]].mean(0), self.x[self.train[0]].std(0) + 1e-6
        self.xs = torch.tensor((self.x - mean) / std, dtype=torch.float32)
        self.us = torch.tensor(self.u, dtype=torch.float32)
        self.val = (self.xs[rows_val], self.us[rows_val], y_val)
        self.frame_scenario = dm.scenarios.frames.scenario.to_numpy()

    def interactions(self) -> np.ndarray:
        x, u = self.x, self.u
        return np.concatenate([x, u, (x[:, :, None] * u[:, None]).reshape(len(x), -1)], 1)


MLP_ROWS = {"mlp-affine": 1, "mlp-polytope": 2, "mlp-free": 0}


def verdicts(design: Design, kind: str, rows, y, seed: int) -> np.ndarray:
    """Learner ``kind`` fitted on the frames ``rows`` (labels ``y``): its verdict on every frame."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    if kind == "linear":
        X = np.concatenate([design.x, design.u], 1)
        return logistic(X[rows], y, seed).predict(X).astype(bool)
    if kind == "linear-affine":
        X = design.interactions()
        return logistic(X[rows], y, seed).predict(X).astype(bool)
    if kind == "gbm":
        X = np.concatenate([design.x_gbm, design.u], 1)
        model = HistGradientBoostingClassifier(**LEARNER, random_state=seed).fit(X[rows], y)
        return model.predict(X).astype(bool)
    model, _ = fit_mlp(design.xs[rows], design.us[rows], y, design.val, MLP_ROWS[kind], seed)
    with torch.no_grad():
        return (model(design.xs, design.us) >= 0).numpy()


def run_backbone(spec, backbone: str, seeds: list[int], fractions: list[float]) -> dict:
    design = Design(spec, backbone)
    dm, test = design.dm, design.dm.splits["test"]
    out = baseline_outputs(dm, ["test"], name=probe_name("linear-probe", backbone))["test"]
    probe = member_decisions(out, "action")[0][0].numpy()
    safe = labels(out, "action").numpy()
    r = Resamples.draw(dm.segments.scenario.to_numpy()[out.segment.numpy()], 2000, seed=0)
    rows_train, y_train = design.train
    result = {"train_frames": int(len(rows_train)), "learners": {}, "curve": []}
    kinds = ["linear", "gbm", "linear-affine", *MLP_ROWS]
    for kind in kinds:
        t0 = time.perf_counter()
        runs = seeds if kind in MLP_ROWS else seeds[:1]
        decs = [
            scored_decisions(test, verdicts(design, kind, rows_train, y_train, s)) for s in runs
        ]
        accs = [balanced_accuracy(d, safe) for d in decs]
        vs = [paired_balanced(r, d, probe, safe) for d in decs]
        result["learners"][kind] = {
            "test_bal": float(np.mean(accs)),
            "per_seed": accs,
            "ci_first_seed": list(accuracy_intervals(r, decs[0], safe)["balanced"]),
            "vs_linear_probe": [(c.delta, list(c.ci)) for c in vs],
            "seconds": (time.perf_counter() - t0) / len(runs),
        }
        shown = ", ".join(
            f"{c.delta * 100:+.1f} [{c.ci[0] * 100:+.1f}, {c.ci[1] * 100:+.1f}]" for c in vs
        )
        print(
            f"{backbone:>10} {kind:>14}: {np.mean(accs) * 100:.1f} "
            f"({', '.join(f'{a * 100:.1f}' for a in accs)}); vs the linear probe {shown}",
            flush=True,
        )
    scenarios = np.unique(design.frame_scenario[rows_train])
    for fraction in fractions:
        for draw in range(1 if fraction >= 1 else len(seeds)):
            rng = np.random.default_rng(draw)
            chosen = rng.choice(scenarios, max(2, round(fraction * len(scenarios))), replace=False)
            keep = np.isin(design.frame_scenario[rows_train], chosen)
            for kind in kinds:
                if kind == "linear-affine":
                    continue
                v = verdicts(design, kind, rows_train[keep], y_train[keep], draw)
                acc = balanced_accuracy(scored_decisions(test, v), safe)
                result["curve"].append(
                    {
                        "fraction": fraction,
                        "draw": draw,
                        "frames": int(keep.sum()),
                        "kind": kind,
                        "test_bal": acc,
                    }
                )
                print(
                    f"{backbone:>10} {fraction:.2f} of train, draw {draw}, {kind:>12}: {acc:.3f}",
                    flush=True,
                )
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spec", default="sweeps/demo.yaml", help="the sweep whose data to use")
    p.add_argument("--backbones", default="ae-conv,random-vit")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument(
        "--fractions", default="0.25,0.5", help="shares of the training scenarios, for the curve"
    )
    p.add_argument("--out", default="experiments/results/affine_ceiling.json")
    args = p.parse_args()
    torch.set_num_threads(2)
    spec = load_spec(args.spec)
    seeds = [int(s) for s in args.seeds.split(",")]
    fractions = [float(f) for f in args.fractions.split(",") if f]
    results = {b: run_backbone(spec, b, seeds, fractions) for b in args.backbones.split(",")}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()

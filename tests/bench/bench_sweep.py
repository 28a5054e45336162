"""Sweep cost at DeepAccident size: where a trial's time goes, the paper grid extrapolated, and
whether training several members at once with ``torch.func`` beats one after another."""

from __future__ import annotations

import os
import tempfile
import time
import warnings

import torch
from torch.func import functional_call, stack_module_state, vmap

from lit_safety.data.synthetic import SyntheticDataModule
from lit_safety.methods.base import hinge
from lit_safety.train import TrainConfig, build_model, train_member

PAPER_FILES = ("sweeps/paper.yaml", "sweeps/paper-large.yaml", "sweeps/paper-ood.yaml")
SPEEDUP_2 = 1.52  # 2 sweep processes against 1, measured on the demo sweep (README)


def paper_grid() -> tuple[dict[tuple[str, str], int], int]:
    """Trials per (method, head) over the paper's three sweep files, and their epochs."""
    from lit_safety.sweep import load_spec

    counts: dict[tuple[str, str], int] = {}
    epochs = set()
    for path in PAPER_FILES:
        spec = load_spec(path)
        epochs.add(spec.max_epochs)
        for pair in spec.pairs:
            counts[(pair.method, pair.head)] = counts.get((pair.method, pair.head), 0) + spec.trials
    if len(epochs) != 1:
        raise ValueError(f"the paper's sweep files differ in max_epochs: {sorted(epochs)}")
    return counts, epochs.pop()


def trial_breakdown(dm, kinds, epochs: int = 2) -> dict:
    """Seconds per epoch and the fixed cost (MLflow run, test, saving) of one tracked trial."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp}/mlflow.db"
        for method, head in kinds:
            times = {}
            for n in (1, epochs + 1):
                cfg = TrainConfig(method=method, backbone="synthetic", max_epochs=n, progress=False,
                                  hparams={"head": head}, register=False, out=tmp)  # fmt: skip
                t = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    train_member(cfg, datamodule=dm)
                times[n] = time.perf_counter() - t
            per_epoch = (times[epochs + 1] - times[1]) / epochs
            out[(method, head)] = (per_epoch, times[1] - per_epoch)
    return out


def _sub(tensors: dict, prefix: str) -> dict:
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}


def stacked_speed(dm, k: int = 5, steps: int = 30) -> tuple[float, float]:
    """DH members: k models one after another vs. k models vmapped over stacked parameters.

    Both paths run the same functional DH loss, so only the stacking differs.
    """
    torch.manual_seed(0)
    models = [build_model(TrainConfig(method="dh", backbone="synthetic"), dm) for _ in range(k)]
    template = models[0]
    hp = template.hparams
    batches = [b for _, b in zip(range(steps), dm.train_dataloader(), strict=False)]

    def dh_loss(params, buffers, emb, u, safe):
        tensors = {**params, **buffers}
        scale = buffers["control_scale"]
        x = functional_call(template.encoder, _sub(tensors, "encoder."), (emb, u / scale))
        out = functional_call(template.hyperplane, _sub(tensors, "hyperplane."), (x[:, :-1],))
        v = (out[..., :2] / scale * u[:, :-1]).sum(-1) + out[..., 2]
        return hinge(v, safe[:, :-1], hp.eps, hp.gamma_pos, hp.gamma_neg)

    def unpack(batch):
        return batch["embeddings"]["synthetic"], batch["controls"], batch["action_safe"]

    each = [({n: p for n, p in m.named_parameters()}, dict(m.named_buffers())) for m in models]
    opts = [torch.optim.Adam(m.parameters(), lr=1e-3) for m in models]
    t = time.perf_counter()
    for batch in batches:
        for (params, buffers), opt in zip(each, opts, strict=True):
            loss = dh_loss(params, buffers, *unpack(batch))
            opt.zero_grad()
            loss.backward()
            opt.step()
    sequential = time.perf_counter() - t

    params, buffers = stack_module_state(models)
    opt = torch.optim.Adam(params.values(), lr=1e-3)
    t = time.perf_counter()
    for batch in batches:
        emb, u, safe = (x.expand(k, *x.shape) for x in unpack(batch))
        loss = vmap(dh_loss)(params, buffers, emb, u, safe).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    stacked = time.perf_counter() - t
    return sequential, stacked


def main(segments: int = 11_400, cameras: int = 6, dim: int = 768) -> None:
    dm = SyntheticDataModule(segments, cameras, dim, batch_size=48)
    dm.setup()
    grid, max_epochs = paper_grid()
    parts = trial_breakdown(dm, grid)
    print(f"one tracked trial at DeepAccident size ({segments * 5} frames x {cameras} x {dim}):")
    total = 0.0
    for (method, head), (epoch, fixed) in parts.items():
        n = grid[(method, head)]
        cost = n * (max_epochs * epoch + fixed)
        total += cost
        print(f"  {method:6s} {head:6s}: {epoch:5.2f} s/epoch (train + val), {fixed:5.2f} s fixed per trial "
              f"(MLflow run, test pass, save); {n} trials x {max_epochs} epochs = {cost / 60:5.1f} min")  # fmt: skip
    print(f"  the paper's grid ({', '.join(PAPER_FILES)}: {sum(grid.values())} trials x {max_epochs} epochs), "
          f"extrapolated from 1- and 3-epoch runs of each kind: one process {total / 60:.1f} min, "
          f"2 processes about {total / SPEEDUP_2 / 60:.1f} min (the demo's measured {SPEEDUP_2}x)")  # fmt: skip
    seq, stk = stacked_speed(dm)
    print(
        f"  5 DH members for 30 steps: {seq:.2f} s one after another, {stk:.2f} s stacked with torch.func.vmap "
        f"(stacked/sequential = {stk / seq:.2f})"
    )


if __name__ == "__main__":
    main()

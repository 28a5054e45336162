"""Sweep cost at DeepAccident size: where a trial's time goes, the paper grid extrapolated, and
whether training several members at once with ``torch.func`` beats one after another."""

from __future__ import annotations

import os
import tempfile
import time
import warnings

import lightning as L
import torch
from torch.func import functional_call, stack_module_state, vmap

from lit_safety.data.synthetic import SyntheticDataModule
from lit_safety.methods.base import hinge
from lit_safety.train import TrainConfig, build_model, train_member
from tests.bench.record import record

PAPER_FILES = ("sweeps/paper.yaml", "sweeps/paper-large.yaml", "sweeps/paper-ood.yaml")


def _latents(spec) -> list[int]:
    """The state widths a file's trials draw: its ``latent`` choices (each equally likely under
    random sampling), its fixed value, or the default. Width 32 trains slower than 16, so a grid
    timed at 16 alone would flatter the files that search it.
    """
    rule = spec.search.get("latent")
    if isinstance(rule, dict) and "choices" in rule:
        return list(rule["choices"])
    return [spec.fixed.get("latent", 16)]


def paper_grid() -> tuple[dict[tuple[str, str, int], float], int]:
    """Trials per (method, head, latent) over the paper's three sweep files, and their epochs."""
    from lit_safety.sweep import load_spec

    counts: dict[tuple[str, str, int], float] = {}
    epochs = set()
    for path in PAPER_FILES:
        spec = load_spec(path)
        epochs.add(spec.max_epochs)
        latents = _latents(spec)
        for pair in spec.pairs:
            for latent in latents:
                key = (pair.method, pair.head, latent)
                counts[key] = counts.get(key, 0) + spec.trials / len(latents)
    if len(epochs) != 1:
        raise ValueError(f"the paper's sweep files differ in max_epochs: {sorted(epochs)}")
    return counts, epochs.pop()


class EpochClock(L.Callback):
    """Each epoch's seconds, training and validation both (Lightning validates inside it)."""

    def __init__(self):
        self.times: list[float] = []

    def on_train_epoch_start(self, trainer, module):
        self.t = time.perf_counter()

    def on_train_epoch_end(self, trainer, module):
        self.times.append(time.perf_counter() - self.t)


def trial_breakdown(dm, kinds, epochs: int = 3) -> dict:
    """Seconds per epoch and the fixed cost (MLflow run, test, saving) of one tracked trial.

    The epoch is the quickest of ``epochs`` timed ones, and the fixed cost what a one-epoch
    trial took beyond its epoch: on a shared machine a difference of two whole runs was noise
    (it gave negative fixed costs).
    """
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp}/mlflow.db"
        for method, head, latent in [next(iter(kinds)), *kinds]:  # the first: a warm-up
            clocks, totals = {}, {}
            for n in (1, epochs):
                cfg = TrainConfig(
                    method=method,
                    backbone="synthetic",
                    max_epochs=n,
                    progress=False,
                    hparams={"head": head, "latent": latent},
                    register=False,
                    out=tmp,
                )
                clocks[n] = EpochClock()
                t = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    train_member(cfg, datamodule=dm, callbacks=[clocks[n]])
                totals[n] = time.perf_counter() - t
            times = sorted(clocks[epochs].times)
            fixed = totals[1] - clocks[1].times[0]
            out[(method, head, latent)] = (times[0], fixed, times[len(times) // 2])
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


def _concurrent_worker(args) -> dict:
    """One of two sweep processes measured at once, each with one torch thread (the policy)."""
    segments, cameras, dim, grid = args
    torch.set_num_threads(1)
    dm = SyntheticDataModule(segments, cameras, dim, batch_size=48)
    dm.setup()
    return trial_breakdown(dm, grid)


def grid_minutes(parts: dict, grid: dict, max_epochs: int, median: bool = False) -> float:
    """Minutes for every trial: epochs at the quickest (or the median) epoch, plus fixed."""
    epoch = 2 if median else 0
    return sum(n * (max_epochs * parts[k][epoch] + parts[k][1]) for k, n in grid.items()) / 60


def main(segments: int = 11_400, cameras: int = 6, dim: int = 768) -> None:
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    grid, max_epochs = paper_grid()
    dm = SyntheticDataModule(segments, cameras, dim, batch_size=48)
    dm.setup()
    threads = torch.get_num_threads()
    solo = trial_breakdown(dm, grid)
    del dm
    with ProcessPoolExecutor(2, mp_context=get_context("spawn")) as pool:
        pair = list(pool.map(_concurrent_worker, [(segments, cameras, dim, grid)] * 2))
    # each of the two processes trains half the trials, both under the other's load
    both = {
        k: tuple((a + b) / 2 for a, b in zip(pair[0][k], pair[1][k], strict=True)) for k in grid
    }
    print(
        f"one tracked trial at DeepAccident size ({segments * 5} frames x {cameras} x {dim}, "
        f"batch 48); seconds per epoch (train + val) and fixed per trial (MLflow run, test "
        f"pass, save), alone with {threads} threads | one of 2 processes at once, 1 thread each:"
    )
    for (method, head, latent), n in grid.items():
        (e1, f1, _), (e2, f2, _) = solo[(method, head, latent)], both[(method, head, latent)]
        print(
            f"  {method:6s} {head:6s} latent {latent:2d}: {e1:5.2f} s/epoch {f1:5.2f} s fixed | "
            f"{e2:5.2f} s/epoch {f2:5.2f} s fixed; {n:g} trials x {max_epochs} epochs"
        )
    one, two = grid_minutes(solo, grid, max_epochs), grid_minutes(both, grid, max_epochs) / 2
    two_median = grid_minutes(both, grid, max_epochs, median=True) / 2
    print(
        f"  the paper's grid ({', '.join(PAPER_FILES)}: {sum(grid.values()):g} trials x "
        f"{max_epochs} "
        f"epochs; `latent` drawn from each file's choices), extrapolated from 1- and 3-epoch runs "
        f"of each kind (the quickest epoch): one process "
        f"({threads} threads) {one:.1f} min; 2 processes x 1 thread (`--workers 2`, the default "
        f"on 2 cores) {two:.1f} min ({one / two:.2f}x); at the median epoch {two_median:.1f} min"
    )
    settings = f"{sum(grid.values()):g} trials x {max_epochs} epochs, DeepAccident size"
    record("the paper's sweep grid, 2 workers", two, "min", "one process", one, settings)
    dm = SyntheticDataModule(segments, cameras, dim, batch_size=48)
    dm.setup()
    seq, stk = stacked_speed(dm)
    print(
        f"  5 DH members for 30 steps: {seq:.2f} s one after another, {stk:.2f} s stacked with "
        "torch.func.vmap "
        f"(stacked/sequential = {stk / seq:.2f})"
    )


if __name__ == "__main__":
    main()

"""Member training cost at DeepAccident size: seconds per epoch, Lightning overhead, peak memory."""

from __future__ import annotations

import resource
import time
import warnings

import lightning as L
import torch

from lit_safety.data.synthetic import SyntheticDataModule
from lit_safety.train import TrainConfig, build_model
from tests.bench.record import record


class EpochTimer(L.Callback):
    def __init__(self):
        self.times = []

    def on_train_epoch_start(self, trainer, module):
        self.t = time.perf_counter()

    def on_train_epoch_end(self, trainer, module):
        self.times.append(time.perf_counter() - self.t)


def raw_epoch(model, loader) -> float:
    opt = model.configure_optimizers()
    model.train()
    t = time.perf_counter()
    for batch in loader:
        loss = model.losses(batch, model.encode(batch))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return time.perf_counter() - t


class OneSegment(torch.utils.data.Dataset):
    """The data as a first loop reads it: one segment per ``__getitem__``, batched by the
    default collate. The platform's loader takes a batch of indices and gathers it in one op."""

    def __init__(self, windows):
        self.windows = windows

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict:
        batch = self.windows[[i]]
        return {
            k: {name: t[0] for name, t in v.items()} if isinstance(v, dict) else v[0]
            for k, v in batch.items()
        }


def naive_epoch(model, windows) -> float:
    """The same model, loss and optimiser over ``OneSegment`` batches of 48."""
    return raw_epoch(model, torch.utils.data.DataLoader(OneSegment(windows), 48, shuffle=True))


def main(segments: int = 11_400, cameras: int = 6, dim: int = 768) -> None:
    t = time.perf_counter()
    dm = SyntheticDataModule(segments, cameras, dim, batch_size=48)
    dm.setup()
    n_train = len(dm.splits["train"])
    print(
        f"synthetic DeepAccident-size data: {segments * 5} frames x {cameras} cameras x {dim} "
        f"({time.perf_counter() - t:.1f} s to build); {n_train} train segments, batch 48"
    )
    for method, head in (
        ("idbf", "member"),
        ("sablas", "member"),
        ("dh", "member"),
        ("idbf", "deeper"),
    ):
        torch.manual_seed(0)
        model = build_model(
            TrainConfig(method=method, backbone="synthetic", hparams={"head": head}), dm
        )
        timer = EpochTimer()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            trainer = L.Trainer(
                max_epochs=2,
                logger=False,
                enable_checkpointing=False,
                enable_progress_bar=False,
                enable_model_summary=False,
                callbacks=[timer],
                inference_mode=False,
                num_sanity_val_steps=0,
                limit_val_batches=0,
            )
            trainer.fit(model, datamodule=dm)
        lightning_s = min(timer.times)
        raw_s = raw_epoch(model, dm.train_dataloader())
        naive_s = naive_epoch(model, dm.splits["train"])
        print(
            f"  {method:6s} {head:6s}: {lightning_s:5.2f} s/epoch with Lightning, {raw_s:5.2f} s "
            f"as a plain loop (Lightning/plain = {lightning_s / raw_s:.2f}), {naive_s:5.2f} s as "
            f"a naive loop, a segment per item (Lightning/naive = {lightning_s / naive_s:.2f})"
        )
        settings = f"{method} {head}, {n_train} segments, {cameras} x {dim}, batch 48"
        record("member epoch with Lightning", lightning_s, "s", "naive loop", naive_s, settings)
        record("member epoch with Lightning", lightning_s, "s", "plain loop", raw_s, settings)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a sweep worker's policy
    for method in ("idbf", "sablas"):
        models = {}
        for width in (256, 128):  # f and g's hidden units: the default before 2026-12-19 and now
            torch.manual_seed(0)
            hp = {"dynamics_hidden": width}
            models[width] = build_model(
                TrainConfig(method=method, backbone="synthetic", hparams=hp), dm
            )
        best = dict.fromkeys(models, float("inf"))
        for _ in range(3):  # interleaved, the quickest of 3 each: the shared machine drifts
            for w, model in models.items():
                best[w] = min(best[w], raw_epoch(model, dm.train_dataloader()))
        print(
            f"  {method:6s} dynamics nets of 256 / 128 hidden units, 1 thread: {best[256]:5.2f} / "
            f"{best[128]:5.2f} s per plain epoch ({best[256] / best[128]:.2f}x)"
        )
    torch.set_num_threads(threads)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak resident memory of this process: {peak:.0f} MB")


if __name__ == "__main__":
    main()

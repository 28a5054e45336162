"""What each ``lit-safety`` command does: its config dataclass (or parameters) and its runner.

``cli.py`` turns each dataclass into the command's flags; a runner takes the built config.
Heavy libraries (the simulator, Optuna, Lightning, torch's loaders) are imported inside the
runner that needs them, so that ``lit-safety --help`` and every other command start fast; the
heavy configs (``TrainConfig``, ``DemoConfig``, ``CollectConfig``) are named by string.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lit_safety.config import (
    DataConfig,
    DatasetConfig,
    require,
    require_accelerator,
    require_positive,
)
from lit_safety.errors import DataError


@dataclass(kw_only=True)
class PretrainConfig(DatasetConfig):
    """Pre-training of the ae-conv backbone on a dataset's frames."""

    out: str | None = None  # weights file (default: $LIT_SAFETY_WEIGHTS/ae-conv.safetensors)
    epochs: int = 6  # passes over the sampled frames
    max_frames: int = 3000  # frames sampled for training
    seed: int = 0  # the frames' sample and the initial weights
    objects_weight: float = 1.0  # also regress the label files' objects (0: reconstruction only)
    force: bool = False  # train again even if the weights exist
    progress: bool = True  # a progress bar

    def check(self, source: str = "pretrain-backbone") -> None:
        require_positive(source, {"objects_weight": self.objects_weight, "seed": self.seed}, 0)
        require_positive(source, {"epochs": self.epochs, "max_frames": self.max_frames})


@dataclass(kw_only=True)
class EmbedConfig(DatasetConfig):
    """Embedding every frame and camera of a dataset with frozen backbones, once."""

    backbone: list[str]  # registered backbone names (lit-safety backbones lists them)
    weights: str | None = None  # local weights (file or folder) for the backbone
    batch_frames: int = 32  # frames per batch (each with all its cameras)
    workers: int = 2  # image decoding processes
    progress: bool = True  # a progress bar
    device: str = "cpu"  # cpu, cuda, cuda:N, or auto (cuda where this machine has one)
    shard: str = "0/1"  # i/n: embed the i-th of n frame ranges (n processes or machines, one store)
    precision: str = "auto"  # 32, 16-mixed, bf16-mixed; auto: 16-mixed on CUDA, else 32

    def shard_of(self, source: str = "embed") -> tuple[int, int]:
        i, _, n = self.shard.partition("/")
        ok = i.isdigit() and n.isdigit() and 0 <= int(i) < int(n)
        require(ok, source, "shard", "i/n with 0 <= i < n, e.g. 0/4", self.shard)
        return int(i), int(n)

    def torch_device(self, source: str = "embed") -> str:
        import torch

        if self.device == "auto":
            return "cuda" if torch.cuda.is_available() else "cpu"
        kind = self.device.split(":")[0]
        require(kind in ("cpu", "cuda"), source, "device", "cpu, cuda, cuda:N or auto", self.device)
        require(
            kind == "cpu" or torch.cuda.is_available(),
            source,
            "device",
            "a device this machine has (torch.cuda.is_available() is False here)",
            self.device,
        )
        return self.device


@dataclass(kw_only=True)
class SummaryConfig(DataConfig):
    """The data module's summary of a dataset."""

    backbones: list[str] = field(default_factory=lambda: ["random-vit"])  # whose stores to read
    # read every image again and name those changed in place since their digests were cached
    # (the dataset hash trusts an unchanged size and mtime), and the stores they leave stale
    verify: bool = False
    # print the share of unsafe actions by failure kind and by control bin: the lateral
    # acceleration the steering asks at the ego's speed, and the acceleration
    label_mix: bool = False


@dataclass
class SweepRunConfig:
    """One sweep file's run, on this machine."""

    spec: str  # the sweep file, e.g. sweeps/demo.yaml
    storage: str | None = None  # Optuna storage URL (sqlite:///…, postgresql://…, journal:PATH)
    trials: int | None = None  # overrides the file's trials per pair
    register: bool = True  # false: run trials only (extra workers)
    accelerator: str | None = None  # overrides the file's (cpu, gpu, mps, auto)
    workers: int = 0  # processes on this machine, each taking whole pairs and its share of
    # cores; 0: one per core, at most one per pair
    seed: int | None = None  # a replicate: the file's sweep with this seed, pool <name>-s<seed>


@dataclass
class EnsemblesConfig:
    """Every ensemble of a spec, built from the registry and scored."""

    spec: str  # ensemble spec, e.g. sweeps/ensembles-demo.yaml
    dry_run: bool = False  # list the members the spec resolves to, score nothing
    eval_data: list[str] = field(default_factory=list)  # score-only datasets: a section each


def run_collect(cfg: CollectConfig, progress: bool = True) -> None:  # noqa: F821
    from lit_safety.data.highway import collect  # the simulator: gymnasium and highway-env

    cfg.check()
    print(collect(cfg, progress=progress))


def run_pretrain(cfg: PretrainConfig) -> None:
    from lit_safety.backbones.autoencoder import default_path, pretrain_on

    cfg.check()
    out = Path(cfg.out) if cfg.out else default_path()
    if out.exists() and not cfg.force:
        print(f"[pretrain-backbone] {out} exists; keeping it (--force true to train again)")
        return
    path = pretrain_on(
        cfg.scenarios(),
        out,
        cfg.max_frames,
        cfg.epochs,
        cfg.seed,
        progress=cfg.progress,
        objects_weight=cfg.objects_weight,
    )
    print(f"[pretrain-backbone] wrote {path}")


def run_embed(cfg: EmbedConfig) -> None:
    from lit_safety.backbones import create_backbone
    from lit_safety.data.embedding import PRECISIONS, embed  # torch's DataLoader, image readers

    require(bool(cfg.backbone), "embed", "backbone", "at least one backbone name", cfg.backbone)
    require_positive("embed", {"batch_frames": cfg.batch_frames})
    require_positive("embed", {"workers": cfg.workers}, 0)

    shard, device = cfg.shard_of(), cfg.torch_device()
    require(
        cfg.precision in ("auto", *PRECISIONS),
        "embed",
        "precision",
        f"auto, {', '.join(list(PRECISIONS)[:-1])} or {list(PRECISIONS)[-1]}",
        cfg.precision,
    )
    s = cfg.scenarios()
    backbones = [create_backbone(name, weights=cfg.weights) for name in cfg.backbone]
    # one pass for every backbone: each image is decoded once
    stores = embed(
        s,
        backbones,
        cfg.store_root,
        batch_frames=cfg.batch_frames,
        workers=cfg.workers,
        progress=cfg.progress,
        device=device,
        shard=shard,
        precision=cfg.precision,
    )
    for store in stores:
        if store is None:  # another shard completes it
            continue
        m = store.manifest
        print(
            f"[embed] {store.path}: {m['frames']} frames x {len(m['cameras'])} cameras x "
            f"{m['embed_dim']} ({m['backbone']}, weights {m['weights_hash']})"
        )


def run_relocate() -> None:
    """Point a moved or copied checkout's local tracking store (``mlruns/mlflow.db``) at the
    folder it now sits in: every stored artifact path is rewritten from the old folder.
    """
    from lit_safety.members import local_store, relocate_store

    db = local_store()
    if db is None or not db.exists():
        print("[members] the tracking store is not a local SQLite file: nothing to relocate")
        return
    old, changed = relocate_store(db)
    if not changed:
        print(f"[members] {db}: already names this folder")
        return
    print(f"[members] {db}: {changed} stored paths moved from {old} to {db.parent.resolve()}")


def run_summary(cfg: SummaryConfig) -> None:
    import pandas as pd

    cfg.check_data("data")
    if cfg.verify:
        return run_verify(cfg)
    if cfg.label_mix:
        return run_label_mix(cfg)
    # the splits and the stores' shapes, without Lightning and without reading an embedding
    from lit_safety.data.labels import segment_counts
    from lit_safety.data.splits import check_splits, open_stores, split_segments

    s = cfg.scenarios()
    stores = open_stores(s, cfg.backbones, cfg.store_root)
    segments = split_segments(
        s,
        ood_towns=cfg.ood_towns,
        val_fraction=cfg.val_fraction,
        test_fraction=cfg.test_fraction,
        split_seed=cfg.split_seed,
    )
    check_splits(segments, cfg.data, score_only=False, val_fraction=cfg.val_fraction)
    widths = {b: int(store.array.shape[-1]) for b, store in stores.items()}
    print(
        f"dataset {s.root}: {s.frames.scenario.nunique()} scenarios ({s.accident_scenarios} with "
        f"a collision), {len(s.frames)} frames, {len(s.cameras)} cameras, control dim "
        f"{s.controls().shape[1]}"
    )
    print(f"backbones: {widths}")
    with pd.option_context("display.max_rows", 200):
        print(segment_counts(segments))


def run_label_mix(cfg: SummaryConfig) -> None:
    """``data --label_mix``: what the unsafe actions run into, by control bin."""
    import pandas as pd

    from lit_safety.data.label_mix import dataset_label_mix
    from lit_safety.data.objects import ego_speed, frames_objects

    s = cfg.scenarios()
    table = dataset_label_mix(s, ego_speed(frames_objects(s, k=0)))
    print(f"[data] {s.root}: {len(s.frames)} frames, the label mix of their recorded controls")
    with pd.option_context("display.max_rows", 50, "display.width", 200):
        print(table.to_string(index=False))


def run_verify(cfg: SummaryConfig) -> None:
    """``data --verify``: every image's bytes against its cached digest, then every store."""
    from lit_safety.data.digests import verify_digests
    from lit_safety.data.store import stale_stores

    s = cfg.scenarios()

    def shown(done: int, total: int) -> None:
        if done % 5000 == 0 or done == total:
            print(f"[data] verified {done}/{total} images", flush=True)

    changed = verify_digests(s.root, s.images, shown)
    stale = stale_stores(s, cfg.store_root)
    print(f"[data] {s.root}: {len(s.images)} images, dataset hash {s.content_hash()}")
    if changed:
        raise DataError(
            f"{s.root}: {len(changed)} image(s) changed in place since their digests were taken: "
            f"{', '.join(changed[:10])}{' ...' if len(changed) > 10 else ''}; stale stores: "
            f"{', '.join(stale) or 'none'} (run `lit-safety embed` again)"
        )
    print(f"[data] every image matches its digest; stale stores: {', '.join(stale) or 'none'}")


def run_train(cfg: TrainConfig) -> None:  # noqa: F821
    from lit_safety.members import registered_name
    from lit_safety.train import train_member

    r = train_member(cfg)
    name = registered_name(cfg.method, cfg.backbone, r.model.hparams.head)
    shown = {k: round(v, 4) for k, v in r.metrics.items() if k.endswith("acc") or k == "best_epoch"}
    print(f"[train] {name} seed {cfg.seed}: {shown}")
    where = f"registered as {name} version {r.version}" if r.version else "not registered"
    print(f"[train] member saved at {r.folder}; {where}")


def run_members(
    name: str | None = None,  # one registered model's versions only
    ensembles: bool = False,  # the fitted ensembles instead, with their aliases and scores
) -> None:
    """Print the registered members as a table (``--name``: one registered model;
    ``--ensembles true``: the fitted ensembles instead, with their aliases and scores).
    """
    import pandas as pd

    from lit_safety.members import list_members, tracking_uri

    df = list_members(name, kind="ensemble" if ensembles else "member")
    if df.empty:
        print(f"no registered {'ensembles' if ensembles else 'members'} in {tracking_uri()}")
        return
    with pd.option_context(
        "display.max_rows", 500, "display.width", 200, "display.max_columns", 20
    ):
        print(df.drop(columns=["run_id"]).to_string(index=False))


def run_sweep(cfg: SweepRunConfig) -> None:
    from lit_safety.sweep import load_spec, run_sweep  # Optuna and the trial loop

    spec = load_spec(cfg.spec)
    if cfg.seed is not None:
        spec = spec.replicate(cfg.seed)
    spec.storage = cfg.storage or spec.storage
    spec.trials = cfg.trials or spec.trials
    spec.accelerator = cfg.accelerator or spec.accelerator
    require_accelerator(cfg.spec, spec.accelerator)
    run_sweep(spec, register=cfg.register, workers=cfg.workers)


def run_sweep_status(
    spec: str,  # the sweep file, e.g. sweeps/demo.yaml
    seed: int | None = None,  # its replicate with this seed (pool <name>-s<seed>)
) -> None:
    """Trials, best value and pool per pair of a sweep file (``--seed K``: of its replicate K)."""
    from lit_safety.sweep import load_spec, sweep_status

    s = load_spec(spec)
    s = s if seed is None else s.replicate(seed)
    print(
        f"sweep {s.name}: storage {s.storage_url}, {s.trials} trials and a pool of "
        f"{s.pool_size} per pair, objective {s.objective}"
    )
    print(sweep_status(s).to_string(index=False))


def run_ensembles(cfg: EnsemblesConfig) -> None:
    if cfg.dry_run:  # the registry only: answers without loading Lightning or the build
        from lit_safety.ensembles.spec import dry_run

        return dry_run(cfg.spec)
    from lit_safety.ensembles.run import build_ensembles

    build_ensembles(cfg.spec, eval_data=cfg.eval_data)


def run_closed_loop(
    spec: str,  # a closed-loop spec, e.g. sweeps/closed-loop-demo.yaml (--filter: its old name)
) -> None:
    """highway-env episodes with and without the safety filters of a closed-loop spec."""
    from lit_safety.filter.closed_loop import evaluate  # the simulator

    evaluate(spec)


def run_demo(cfg: DemoConfig) -> None:  # noqa: F821
    from lit_safety.demo import run_demo as run

    cfg.check("demo")
    seconds = run(cfg)
    print("[demo] stage seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items()))


def run_backbones() -> None:
    """List the registered backbones."""
    from lit_safety.backbones import backbone_names

    print("\n".join(backbone_names()))


TRAIN, COLLECT = (
    "lit_safety.train_config:TrainConfig",
    "lit_safety.data.collect_config:CollectConfig",
)
# command -> (help, config dataclass or "module:Class" (imported only when that command runs, as
# the heavy ones load Lightning), or None for a runner whose parameters are the flags, runner)
COMMANDS = {
    "collect": ("collect highway-env scenarios in DeepAccident layout", COLLECT, run_collect),
    "pretrain-backbone": (
        "pre-training of the ae-conv backbone: reconstruction and the label files' objects",
        PretrainConfig,
        run_pretrain,
    ),
    "embed": ("embed every frame and camera once with frozen backbones", EmbedConfig, run_embed),
    "data": (
        "the data module's summary: segments per label, town and split",
        SummaryConfig,
        run_summary,
    ),
    "train": ("train one member, log it to MLflow and register it", TRAIN, run_train),
    "members": (
        "registered members",
        None,
        {"list": run_members, "relocate": run_relocate},
    ),
    "sweep": (
        "Optuna sweeps that grow pools",
        None,
        {"run": run_sweep, "status": run_sweep_status},
    ),
    "ensembles": (
        "build and score every ensemble of a spec (paper Tables 1, 2)",
        EnsemblesConfig,
        run_ensembles,
    ),
    "closed-loop": ("highway-env episodes with and without safety filters", None, run_closed_loop),
    "demo": (
        "the paper's whole study on highway-env, incremental (make demo)",
        "lit_safety.demo_config:DemoConfig",
        run_demo,
    ),
    "backbones": ("list the registered backbones", None, run_backbones),
}
TRAIN_ONLY = {"hparams", "tags", "parent_run_id", "run_name", "track"}  # set by sweeps, not users

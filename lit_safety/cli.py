"""The ``lit-safety`` command line: one subcommand per stage of the data flow.

lit-safety collect --out data/highway-demo          # highway-env scenarios, DeepAccident layout
lit-safety pretrain-backbone --data data/highway-demo
lit-safety embed --data data/highway-demo --backbone ae-conv
lit-safety data --data data/highway-demo --backbones ae-conv random-vit --ood-towns two-way exit
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def _add_data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset folder in DeepAccident layout")
    p.add_argument(
        "--cameras", nargs="+", help="camera folders to use (default: the dataset's own)"
    )
    p.add_argument(
        "--labels",
        default="auto",
        choices=["auto", "revised", "counterfactual", "rule"],
        help="labels: the authors' *_revised.txt lists, the simulator's counterfactual labels, "
        "the collision-flag rule, or auto (in that order, what the dataset has)",
    )
    p.add_argument("--window", type=int, default=5, help="frames per segment (T)")
    p.add_argument("--store-root", help="where embedding stores live (default: DATA/embeddings)")


def cmd_collect(a: argparse.Namespace) -> None:
    from lit_safety.data.highway import CollectConfig, collect

    cfg = CollectConfig(
        out=a.out,
        scenario_types=a.types,
        episodes_per_type=a.episodes,
        seconds=a.seconds,
        view_size=a.view_size,
        vehicles=a.vehicles,
        aggressive_fraction=a.aggressive_fraction,
        explore_rate=a.explore_rate,
        labels=a.labels,
        seed=a.seed,
        workers=a.workers,
    )
    print(collect(cfg, progress=not a.quiet))


def cmd_pretrain(a: argparse.Namespace) -> None:
    from lit_safety.backbones.autoencoder import default_path, pretrain_on
    from lit_safety.data.scenarios import read_scenarios

    out = Path(a.out) if a.out else default_path()
    if out.exists() and not a.force:
        print(f"[pretrain-backbone] {out} exists; keeping it (--force to train again)")
        return
    s = read_scenarios(a.data, a.cameras, a.labels, a.window)
    path = pretrain_on(s, out, a.max_frames, a.epochs, a.seed, progress=not a.quiet)
    print(f"[pretrain-backbone] wrote {path}")


def cmd_embed(a: argparse.Namespace) -> None:
    from lit_safety.backbones import create_backbone
    from lit_safety.data.scenarios import read_scenarios
    from lit_safety.data.store import embed

    s = read_scenarios(a.data, a.cameras, a.labels, a.window)
    for name in a.backbone:
        store = embed(
            s,
            create_backbone(name, weights=a.weights),
            a.store_root,
            batch_frames=a.batch_frames,
            workers=a.workers,
            progress=not a.quiet,
        )
        m = store.manifest
        print(
            f"[embed] {store.path}: {m['frames']} frames x {len(m['cameras'])} cameras x "
            f"{m['embed_dim']} ({m['backbone']}, weights {m['weights_hash']})"
        )


def cmd_data(a: argparse.Namespace) -> None:
    import pandas as pd

    from lit_safety.data.datamodule import SafetyDataModule

    dm = SafetyDataModule(
        a.data,
        a.backbones,
        a.store_root,
        labels=a.labels,
        window=a.window,
        cameras=a.cameras,
        ood_towns=a.ood_towns,
        split_seed=a.split_seed,
    )
    dm.setup()
    s = dm.scenarios
    n_acc = s.accident_scenarios
    print(
        f"dataset {s.root}: {s.frames.scenario.nunique()} scenarios ({n_acc} with a collision), "
        f"{len(s.frames)} frames, {len(s.cameras)} cameras, control dim {dm.control_dim}"
    )
    print(f"backbones: {dm.embed_dims}")
    with pd.option_context("display.max_rows", 200):
        print(dm.summary())


def cmd_train(a: argparse.Namespace) -> None:
    import yaml

    from lit_safety.train import TrainConfig, hyperparameter_defaults, train_member

    raw: dict = {}
    if a.config:
        raw = yaml.safe_load(Path(a.config).read_text()) or {}
        if not isinstance(raw, dict):
            raise KeyError(f"{a.config}: expected a mapping of config keys")
    for key in (
        "method",
        "backbone",
        "seed",
        "data",
        "store_root",
        "ood_towns",
        "split_seed",
        "batch_size",
        "max_epochs",
        "experiment",
        "out",
    ):
        value = getattr(a, key)
        if value is not None:
            raw[key] = value
    for key in hyperparameter_defaults():
        value = getattr(a, key, None)
        if value is not None:
            raw[key] = value
    raw["progress"] = not a.quiet
    raw["register"] = not a.no_register
    cfg = TrainConfig.from_dict(raw, source=a.config or "command line")
    r = train_member(cfg)
    shown = {k: round(v, 4) for k, v in r.metrics.items() if k.endswith("acc") or k == "best_epoch"}
    print(f"[train] {cfg.method}-{cfg.backbone} seed {cfg.seed}: {shown}")
    where = (
        f"registered as {cfg.method}-{cfg.backbone} version {r.version}"
        if r.version
        else "not registered"
    )
    print(f"[train] member saved at {r.folder}; {where}")


def cmd_members(a: argparse.Namespace) -> None:
    import pandas as pd

    from lit_safety.members import list_members, tracking_uri

    df = list_members(a.name)
    if df.empty:
        print(f"no registered members in {tracking_uri()}")
        return
    with pd.option_context(
        "display.max_rows", 500, "display.width", 200, "display.max_columns", 20
    ):
        print(df.drop(columns=["run_id"]).to_string(index=False))


def cmd_sweep(a: argparse.Namespace) -> None:
    from lit_safety.sweep import load_spec, run_sweep, sweep_status

    if a.args[0] == "status":
        if len(a.args) != 2:
            raise KeyError("usage: lit-safety sweep status SWEEP_FILE")
        spec = load_spec(a.args[1])
        print(
            f"sweep {spec.name}: storage {spec.storage_url}, {spec.trials} trials and a pool of "
            f"{spec.pool_size} per pair, objective {spec.objective}"
        )
        print(sweep_status(spec).to_string(index=False))
        return
    if len(a.args) != 1:
        raise KeyError("usage: lit-safety sweep SWEEP_FILE  |  lit-safety sweep status SWEEP_FILE")
    spec = load_spec(a.args[0])
    if a.storage:
        spec.storage = a.storage
    if a.trials:
        spec.trials = a.trials
    run_sweep(spec, register=not a.no_register)


def cmd_ensembles(a: argparse.Namespace) -> None:
    from lit_safety.ensembles.run import build_ensembles

    build_ensembles(a.spec, dry_run=a.dry_run, eval_data=a.eval_data or [])


def cmd_closed_loop(a: argparse.Namespace) -> None:
    from lit_safety.filter.closed_loop import evaluate

    evaluate(a.filter)


def cmd_demo(a: argparse.Namespace) -> None:
    import yaml

    from lit_safety.demo import DemoConfig, run_demo

    raw = yaml.safe_load(Path(a.config).read_text()) if a.config else {}
    unknown = set(raw) - set(DemoConfig.__dataclass_fields__)
    if unknown:
        raise KeyError(
            f"{a.config}: unknown key(s) {sorted(unknown)}; known: {sorted(DemoConfig.__dataclass_fields__)}"
        )
    cfg = DemoConfig(**raw)
    if a.test_episodes:
        cfg.test_episodes = a.test_episodes
    cfg.check(a.config or "demo")
    seconds = run_demo(cfg)
    print("[demo] stage seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items()))


def cmd_backbones(a: argparse.Namespace) -> None:
    from lit_safety.backbones import backbone_names

    print("\n".join(backbone_names()))


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes"):
        return True
    if text.lower() in ("0", "false", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def build_parser() -> argparse.ArgumentParser:
    from lit_safety.data.simulator import IND_TYPES
    from lit_safety.train import hyperparameter_defaults

    parser = argparse.ArgumentParser(
        prog="lit-safety", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("collect", help="collect highway-env scenarios in DeepAccident layout")
    p.add_argument("--out", required=True)
    p.add_argument(
        "--types",
        nargs="+",
        default=[*IND_TYPES, "two-way", "exit"],
        help="scenario types (each plays a town)",
    )
    p.add_argument("--episodes", type=int, default=20, help="episodes per scenario type")
    p.add_argument("--seconds", type=float, default=15.0, help="episode length before any crash")
    p.add_argument("--view-size", type=int, default=64, help="camera view size in pixels")
    p.add_argument("--vehicles", type=int, default=20, help="traffic on highway-like roads")
    p.add_argument("--aggressive-fraction", type=float, default=0.8)
    p.add_argument(
        "--explore-rate",
        type=float,
        default=0.2,
        help="per step: the driver holds a random control for a few steps, in any scene",
    )
    p.add_argument(
        "--labels",
        choices=["counterfactual", "rule"],
        default="counterfactual",
        help="counterfactual: the simulator checks each frame's control and state (default); "
        "rule: collision flags only, for the paper's pre-collision rule",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser(
        "pretrain-backbone", help="self-supervised pre-training of the ae-conv backbone"
    )
    _add_data_args(p)
    p.add_argument("--out", help="weights file (default: $LIT_SAFETY_WEIGHTS/ae-conv.safetensors)")
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--max-frames", type=int, default=3000, help="frames sampled for training")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true", help="train again even if weights exist")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_pretrain)

    p = sub.add_parser("embed", help="embed every frame and camera once with frozen backbones")
    _add_data_args(p)
    p.add_argument("--backbone", nargs="+", required=True, help="registered backbone name(s)")
    p.add_argument("--weights", help="local weights (file or folder) for the backbone")
    p.add_argument("--batch-frames", type=int, default=32)
    p.add_argument("--workers", type=int, default=2, help="image decoding processes")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_embed)

    p = sub.add_parser(
        "data", help="print the SafetyDataModule summary: segments per label, town, split"
    )
    _add_data_args(p)
    p.add_argument("--backbones", nargs="+", required=True)
    p.add_argument("--ood-towns", nargs="*", default=[], help="towns held out as ood_test")
    p.add_argument("--split-seed", type=int, default=0)
    p.set_defaults(func=cmd_data)

    p = sub.add_parser("train", help="train one member, log it to MLflow and register it")
    p.add_argument("--config", help="YAML file of config keys and method hyper-parameters")
    p.add_argument("--method", help="idbf, sablas or dh")
    p.add_argument("--backbone", help="whose embedding store to train on")
    p.add_argument("--seed", type=int)
    p.add_argument("--data", help="dataset folder (default data/highway-demo)")
    p.add_argument("--store-root")
    p.add_argument("--ood-towns", nargs="*")
    p.add_argument("--split-seed", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--max-epochs", type=int)
    p.add_argument("--experiment", help="MLflow experiment (default: members)")
    p.add_argument("--out", help="where member files are kept (default mlruns/members)")
    p.add_argument("--no-register", action="store_true", help="train and save, but skip MLflow")
    p.add_argument("--quiet", action="store_true")
    hp = p.add_argument_group("method hyper-parameters (defaults per method)")
    for key, default in sorted(hyperparameter_defaults().items()):
        kind = {bool: _parse_bool, int: int, float: float}.get(type(default), str)
        if key == "hidden":
            hp.add_argument(
                "--hidden", type=int, nargs="+", help="head hidden sizes (overrides --head)"
            )
        else:
            hp.add_argument(
                f"--{key.replace('_', '-')}", dest=key, type=kind, help=f"default {default}"
            )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("members", help="registered members")
    msub = p.add_subparsers(dest="members_command", required=True)
    q = msub.add_parser("list", help="print the registered members as a table")
    q.add_argument("--name", help="one registered model, e.g. idbf-ae-conv")
    q.set_defaults(func=cmd_members)

    p = sub.add_parser(
        "sweep", help="run or resume an Optuna sweep file; 'sweep status FILE' summarises it"
    )
    p.add_argument("args", nargs="+", metavar="[status] SWEEP_FILE")
    p.add_argument(
        "--storage", help="Optuna storage URL (sqlite:///…, postgresql://…, journal:PATH)"
    )
    p.add_argument("--trials", type=int, help="override the file's trials per pair")
    p.add_argument("--no-register", action="store_true", help="run trials only (extra workers)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser(
        "ensembles", help="build and score every ensemble a spec names (paper Tables 1, 2)"
    )
    p.add_argument(
        "--spec", required=True, help="ensemble spec YAML, e.g. sweeps/ensembles-demo.yaml"
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="list the members the spec resolves to, score nothing",
    )
    p.add_argument(
        "--eval-data",
        nargs="+",
        metavar="DIR",
        help="score-only datasets (stores from the same backbone weights): one report section each; "
        "weights, roles and selections stay fitted on the pools' own validation split",
    )
    p.set_defaults(func=cmd_ensembles)

    p = sub.add_parser("closed-loop", help="highway-env episodes with and without safety filters")
    p.add_argument(
        "--filter", required=True, help="closed-loop spec YAML, e.g. sweeps/closed-loop-demo.yaml"
    )
    p.set_defaults(func=cmd_closed_loop)

    p = sub.add_parser(
        "demo", help="the paper's whole study on highway-env, incremental (make demo)"
    )
    p.add_argument(
        "--test-episodes", type=int, help="IND test episodes per scenario type (default 80)"
    )
    p.add_argument(
        "--config", help="YAML of DemoConfig fields (data, train_episodes, sweep, ensembles, ...)"
    )
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("backbones", help="list the registered backbones")
    p.set_defaults(func=cmd_backbones)
    return parser


def main(argv: list[str] | None = None) -> None:
    import warnings

    from lit_safety.backbones import MissingWeights
    from lit_safety.config import ConfigError
    from lit_safety.data.labels import DataError
    from lit_safety.ensembles.spec import SpecError
    from lit_safety.members import RegistryUnavailable
    from lit_safety.sweep import SweepError

    warnings.filterwarnings("ignore", message=".*treespec.*")  # Lightning's own deprecation notice
    warnings.filterwarnings("ignore", message=".*heartbeat_interval.*")  # Optuna: experimental flag
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (DataError, MissingWeights, KeyError, RegistryUnavailable, SweepError, SpecError,
            ConfigError) as e:  # fmt: skip
        if os.environ.get("LIT_SAFETY_DEBUG"):  # the traceback, for a bug report
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"lit-safety {args.command}: error: {msg}", file=sys.stderr)
        print("  (LIT_SAFETY_DEBUG=1 shows the traceback)", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()

"""``make demo``: the paper's whole study on the embedded highway-env default, stage by stage.

    collect -> pretrain -> embed -> sweep -> reference -> ensembles -> closed-loop -> report

Each stage has a fingerprint: its own settings, the files it reads and the fingerprints of the
stages before it. A stage whose fingerprint is unchanged and whose outputs exist is skipped, so
a second run redoes nothing; changing one stage's settings reruns it and what follows. The
long stages resume on their own (collection, embedding and the sweep keep finished work), and a
fingerprint is recorded only once its stage has finished, so a killed demo resumes where it
stopped.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path

from lit_safety.backbones.autoencoder import default_path
from lit_safety.data.collect_config import CollectConfig
from lit_safety.data.scenarios import read_scenarios, shared_reads
from lit_safety.demo_config import DemoConfig
from lit_safety.stages import Stamps, file_digest, fingerprint

# Each stage imports its libraries (Lightning, Optuna, the simulator) inside its function: the
# demo runs only the stages that are not current, and a second demo does no work at all (a
# no-op rerun in 5 s, not the 16 s of importing every stage's libraries; tests/test_layers.py)

STAGES = (
    "collect",
    "pretrain",
    "embed",
    "sweep",
    "reference",
    "ensembles",
    "closed-loop",
    "report",
)


def run_demo(cfg: DemoConfig, log=print) -> dict[str, float]:
    """Run every stage that is not current; returns the seconds each stage took (0 if skipped).

    One function on purpose: the stages in order, each a few lines, read as the study.
    """
    data = Path(cfg.data)
    stamps = Stamps(data.parent / f"{data.name}.stages.json")
    seconds: dict[str, float] = {}
    previous = ""

    def stage(name: str, settings, fn, outputs_exist=lambda: True, restart=None) -> None:
        nonlocal previous
        fp = fingerprint(name, settings, previous)
        if stamps.current(name, fp) and outputs_exist():
            log(f"[demo] {name}: current, skipped", flush=True)
            seconds[name] = 0.0
        else:
            if restart is not None and name in stamps.done:  # finished before, on other inputs
                restart()
            log(f"[demo] {name} ...", flush=True)
            t = time.perf_counter()
            fn()
            seconds[name] = time.perf_counter() - t
            stamps.record(name, fp, seconds[name])
            log(f"[demo] {name}: done in {seconds[name]:.0f} s", flush=True)
        previous = fp

    collect_cfg = dict(
        out=cfg.data,
        seconds=cfg.seconds,
        view_size=cfg.view_size,
        workers=cfg.workers,
        train_episodes=cfg.train_episodes,
        val_episodes=cfg.val_episodes,
    )
    ind = [t for t in cfg.scenario_types if t not in cfg.ood_towns]
    ood = [t for t in cfg.scenario_types if t in cfg.ood_towns]
    plan = [
        (ind, cfg.train_episodes + cfg.val_episodes + cfg.test_episodes),
        (ood, cfg.ood_episodes),
    ]
    # every setting the data depends on, the collector's defaults included (the cameras' trail)
    settings = CollectConfig(**collect_cfg).settings()
    stage(
        "collect",
        [collect_cfg, plan, settings],
        lambda: _collect(collect_cfg, plan),
        lambda: (data / "dataset.json").exists(),
        lambda: _set_aside(data, settings, log),
    )
    # from here on no stage writes the dataset's files: each reads them once
    with shared_reads():
        weights = default_path()
        stage(
            "pretrain",
            [cfg.pretrain_frames, cfg.pretrain_epochs, cfg.pretrain_objects_weight, str(weights)],
            lambda: _pretrain(cfg, weights),
            lambda: weights_current(cfg, weights),
        )
        stage(
            "embed",
            [cfg.backbones, file_digest(weights)],
            lambda: _embed(cfg),
            lambda: _stores_current(cfg),
        )
        # a sweep that finished on other inputs starts its studies afresh; an unfinished one resumes
        # "control-matched": the action labels are trained and scored on control-matched frames;
        # the processes (each with its share of torch threads) change the floating-point sums
        stage(
            "sweep",
            [file_digest(cfg.sweep), "control-matched", f"processes={cfg.workers}"],
            lambda: _sweep(cfg),
            restart=lambda: _forget_studies(cfg, log),
        )
        reference = Path(cfg.reports) / "demo" / "reference.json"
        # "v4": the ground-truth members' camera projection is as wide as the demo sweep's members'
        stage(
            "reference",
            ["v4", cfg.reference_epochs],
            lambda: _reference(cfg, reference),
            reference.exists,
        )
        # "registered": the stage also registers every fitted ensemble (the closed loop names
        # one); "objects-gbm": the report scores the perfect-perception learner beside the
        # control-only one
        stage(
            "ensembles",
            [file_digest(cfg.ensembles), "registered", "objects-gbm"],
            lambda: _ensembles(cfg),
            lambda: (Path(cfg.reports) / "demo" / "table1.md").exists(),
        )
        stage(
            "closed-loop",
            file_digest(cfg.closed_loop),
            lambda: _closed_loop(cfg),
            lambda: (Path(cfg.reports) / "demo" / "closed_loop.md").exists(),
        )
        report = Path(cfg.reports) / "demo" / "index.md"
        inputs = [report.parent / f for f in ("reference.json", "results.json", "closed_loop.csv")]
        stage(
            "report",
            [asdict(cfg), file_digest(*inputs)],
            lambda: _report(cfg, stamps.last_seconds(), report),
            report.exists,
        )
    log(f"[demo] report: {report.resolve()}")
    log("[demo] compare the runs in the MLflow UI: `make ui`, then open http://127.0.0.1:5000")
    return seconds


def _collect(kw: dict, plan: list) -> None:
    from lit_safety.data.highway import CollectConfig, collect

    for types, episodes in plan:
        if types and episodes:
            collect(CollectConfig(**kw, scenario_types=types, episodes_per_type=episodes))


def _set_aside(data: Path, settings: dict, log) -> None:
    """A dataset collected with other settings is renamed, not deleted, before collecting anew."""
    info = data / "dataset.json"
    if not info.exists() or json.loads(info.read_text()).get("settings") == settings:
        return  # the same settings: collection resumes, keeping every finished episode
    n = 1
    while (aside := data.with_name(f"{data.name}.before-{n}")).exists():
        n += 1
    data.rename(aside)
    log(f"[demo] {data} was collected with other settings: moved to {aside}", flush=True)


def _pretrain(cfg: DemoConfig, weights: Path) -> None:
    """ae-conv learns from training scenarios only: no val, test or OOD image shapes it."""
    from lit_safety.backbones.autoencoder import pretrain_on

    s = read_scenarios(cfg.data)
    train = s.frames.scenario[
        (s.frames.split == "train") & ~s.frames.town.isin(cfg.ood_towns)
    ].unique()
    pretrain_on(
        s,
        weights,
        cfg.pretrain_frames,
        cfg.pretrain_epochs,
        scenario_names=train,
        objects_weight=cfg.pretrain_objects_weight,
    )


def _embed(cfg: DemoConfig) -> None:
    from lit_safety.backbones import create_backbone
    from lit_safety.data.embedding import embed

    s = read_scenarios(cfg.data)
    # on 2 cores the forward's two threads already fill the machine: decoding in loader
    # processes beside them made a tenth of the demo's frames 20 % slower (36 s against 30 s,
    # byte-identical stores; AMD EPYC Zen 3, 2026-12-22), so the images decode in-process there
    loaders = 0 if (os.cpu_count() or 1) <= 2 else cfg.workers
    embed(s, [create_backbone(name) for name in cfg.backbones], workers=loaders)


def weights_current(cfg: DemoConfig, weights: Path) -> bool:
    """The weights file holds what this demo pre-trained: on its own data, with its epochs.

    The file's folder is shared ($LIT_SAFETY_WEIGHTS, else ~/.cache): another dataset's
    pre-training (another clone, a script) replaces it, and the stage then runs again.
    """
    meta = weights.with_suffix(".json")
    if not (weights.exists() and meta.exists()):
        return False
    made = json.loads(meta.read_text())
    return (
        Path(str(made.get("dataset", ""))).resolve() == Path(cfg.data).resolve()
        and made.get("epochs") == cfg.pretrain_epochs
        and made.get("objects_weight", 0.0) == cfg.pretrain_objects_weight
    )


def _stores_current(cfg: DemoConfig) -> bool:
    """Every store exists and was made from the data as it is now (its images' contents)."""
    manifests = [Path(cfg.data) / "embeddings" / b / "manifest.json" for b in cfg.backbones]
    if not all(m.exists() for m in manifests):
        return False
    current = read_scenarios(cfg.data).content_hash()
    return all(json.loads(m.read_text()).get("dataset_hash") == current for m in manifests)


def _sweep(cfg: DemoConfig) -> None:
    from lit_safety.sweep import load_spec, run_sweep

    run_sweep(load_spec(cfg.sweep), workers=cfg.workers)


def _forget_studies(cfg: DemoConfig, log) -> None:
    import optuna

    from lit_safety.sweep import load_spec, open_storage

    spec = load_spec(cfg.sweep)
    storage = open_storage(spec.storage_url)
    names = {s.study_name for s in optuna.get_all_study_summaries(storage)}
    for pair in spec.pairs:
        if spec.study_name(pair) in names:
            optuna.delete_study(study_name=spec.study_name(pair), storage=storage)
    log(f"[demo] sweep inputs changed: its studies in {spec.storage_url} start afresh", flush=True)


def _reference(cfg: DemoConfig, out: Path) -> None:
    """Perfect perception: the same methods on the label files' object lines instead of images,
    registered (alias ``reference``) so that the ensembles spec scores them beside the members.
    The control-only baseline is fitted by the ensembles stage itself, on the same splits.
    """
    from lit_safety.data.objects import OBJECTS, build_object_store
    from lit_safety.members import client, registered_name
    from lit_safety.sweep.spec import load_spec
    from lit_safety.train import TrainConfig, train_member

    build_object_store(read_scenarios(cfg.data))
    # the members' architecture, from the demo sweep, so that only the perception differs
    hparams = {"lr": 3e-3}
    if "camera_hidden" in (fixed := load_spec(cfg.sweep).fixed):
        hparams["camera_hidden"] = fixed["camera_hidden"]
    rows = {}
    for method in ("idbf", "dh"):
        tc = TrainConfig(
            method=method,
            backbone=OBJECTS,
            data=cfg.data,
            ood_towns=cfg.ood_towns,
            max_epochs=cfg.reference_epochs,
            progress=False,
            experiment="reference",
            hparams=hparams,
            run_name=f"{method}-ground-truth",
        )
        result = train_member(tc)
        if result.version is not None:
            name = registered_name(method, OBJECTS)
            client().set_registered_model_alias(name, "reference", result.version)
        rows[f"{method.upper()}, ground truth (label object lines, no images)"] = result.metrics
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2))


def _ensembles(cfg: DemoConfig) -> None:
    from lit_safety.ensembles.run import build_ensembles

    build_ensembles(cfg.ensembles)


def _closed_loop(cfg: DemoConfig) -> None:
    from lit_safety.filter.closed_loop import evaluate

    evaluate(cfg.closed_loop)


def _report(cfg: DemoConfig, seconds: dict, out: Path) -> None:
    from lit_safety.report import write_demo_report

    write_demo_report(cfg, seconds, out)

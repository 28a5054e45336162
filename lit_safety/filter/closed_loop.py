"""Closed-loop evaluation in highway-env: the reference driver with and without a safety filter.

The observation path is the one training used: the collector's camera views, each member's own
backbone (weights checked against its embedding store's manifest), the member's state encoder
over the last T frames, its constraint at the current state, then the QP. Episodes are seeded,
so every filter faces the same set.

    lit-safety closed-loop --filter sweeps/closed-loop-demo.yaml
"""

from __future__ import annotations

import json
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

from lit_safety.filter.safety_filter import SafetyFilter

BOUNDS = (np.array([-5.0, -np.pi / 4]), np.array([5.0, np.pi / 4]))  # highway-env's action ranges


@dataclass
class EpisodeStats:
    filter: str
    scenario_type: str
    split: str
    episode: int
    collided: bool
    steps: int
    interventions: int
    correction: float  # mean ||u - u_ref||
    reward: float
    backbone_ms: float
    heads_ms: float
    qp_ms: float


class OnlineEmbedder:
    """Embeds the current views with every backbone the filter's members use."""

    def __init__(self, members, data_root: Path):
        from lit_safety.backbones import create_backbone
        from lit_safety.data.store import EmbeddingStore

        self.backbones = {}
        for m in members:
            name = m.hparams.backbone
            if name in self.backbones:
                continue
            backbone = create_backbone(name)
            manifest = EmbeddingStore(data_root / "embeddings" / name).manifest
            if manifest["weights_hash"] != backbone.weights_hash():
                raise ValueError(f"{name}: weights {backbone.weights_hash()} differ from those that made the "
                                 f"training embeddings ({manifest['weights_hash']})")  # fmt: skip
            self.backbones[name] = backbone

    @torch.no_grad()
    def __call__(self, views: np.ndarray) -> dict[str, torch.Tensor]:
        from PIL import Image

        images = [Image.fromarray(v) for v in views]
        return {
            name: b(torch.stack([b.preprocess(img) for img in images]))
            for name, b in self.backbones.items()
        }


def run_episode(env, driver, grid, flt: SafetyFilter | None, embedder, window: int, steps: int):
    from lit_safety.data.highway import env_action, observe

    history: deque = deque(maxlen=window)
    controls: deque = deque(maxlen=window)
    interventions, corrections, reward = 0, [], 0.0
    timing = np.zeros(3)
    for t in range(steps):
        views = observe(env, grid)
        u_ref = driver.act(env.vehicle, env.road)
        u = u_ref
        if flt is not None:
            t0 = time.perf_counter()
            history.append(embedder(views))
            t1 = time.perf_counter()
            past = [*controls, u_ref][-len(history) :]  # the last entry is not read by the encoder
            batch = {"embeddings": {k: torch.stack([h[k] for h in history])[None] for k in history[0]},
                     "controls": torch.tensor(np.array(past), dtype=torch.float32)[None]}  # fmt: skip
            a, b, _ = flt.constraints_at(batch)
            t2 = time.perf_counter()
            result = flt.filter(a, b, u_ref[None])
            t3 = time.perf_counter()
            u = result.u[0]
            interventions += int(result.intervened[0])
            timing += (t1 - t0, t2 - t1, t3 - t2)
        corrections.append(float(np.linalg.norm(u - u_ref)))
        controls.append(u)
        _, r, *_ = env.step(env_action(u))
        reward += float(r)
        if env.vehicle.crashed:
            return True, t + 1, interventions, float(np.mean(corrections)), reward, timing / (t + 1)
    return False, steps, interventions, float(np.mean(corrections)), reward, timing / steps


def evaluate(spec_path: str, log=print) -> Path:
    from lit_safety.data.driver import DriverStyle, ReferenceDriver
    from lit_safety.data.highway import CollectConfig, make_env, view_grid
    from lit_safety.ensembles.spec import resolve
    from lit_safety.members import client, load_member

    spec = yaml.safe_load(Path(spec_path).read_text())
    data = Path(spec["data"])
    info = json.loads((data / "dataset.json").read_text())
    settings = {
        k: v for k, v in info["settings"].items() if k in CollectConfig.__dataclass_fields__
    }
    cfg = CollectConfig(out=str(data), **settings)
    grid = view_grid(cfg.view_size)
    steps = int(spec.get("seconds", cfg.seconds) * cfg.policy_hz)
    c = client()
    filters: list[tuple[str, SafetyFilter | None, OnlineEmbedder | None]] = []
    for f in spec["filters"]:
        if f.get("aggregation", "none") == "none":
            filters.append((f["name"], None, None))
            continue
        refs = [r for sel in f["members"] for r in resolve(sel, c)]
        if not refs:
            raise KeyError(f"{spec_path}: filter {f['name']} resolves to no registered members")
        if f["aggregation"] == "member":
            refs = refs[:1]
        models = [load_member(r.name, version=r.version)[0] for r in refs]
        filters.append((f["name"], SafetyFilter(models, BOUNDS, f["aggregation"], f.get("solver", "auto")),
                        OnlineEmbedder(models, data)))  # fmt: skip
    window = int(spec.get("window", 5))
    rows: list[EpisodeStats] = []
    torch.set_num_threads(max(1, torch.get_num_threads()))
    for split, types in spec["scenario_types"].items():
        for stype in types:
            for ep in range(int(spec.get("episodes", 5))):
                seed = int(spec.get("seed", 10_000)) + 1000 * sum(map(ord, stype)) + ep
                for name, flt, embedder in filters:
                    rng = np.random.default_rng(seed)
                    env = make_env(stype, cfg)
                    env.reset(seed=seed)
                    driver = ReferenceDriver(
                        DriverStyle.sample(rng, cfg.aggressive_fraction), rng, 1 / cfg.policy_hz
                    )
                    out = run_episode(env, driver, grid, flt, embedder, window, steps)
                    env.close()
                    collided, n, interventions, corr, reward, ms = out
                    rows.append(EpisodeStats(name, stype, split, ep, collided, n, interventions, corr, reward,
                                             *(1000 * ms)))  # fmt: skip
            log(
                f"[closed-loop] {split} {stype}: {spec.get('episodes', 5)} episodes x {len(filters)} filters",
                flush=True,
            )
    return write_results(spec, rows, log)


def write_results(spec: dict, rows: list[EpisodeStats], log) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import mlflow
    import pandas as pd

    from lit_safety.members import experiment_id

    folder = Path(spec.get("reports", "reports")) / spec.get("name", "closed-loop")
    folder.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame([r.__dict__ for r in rows])
    df.to_csv(folder / "closed_loop_episodes.csv", index=False)
    table = df.groupby(["split", "filter"], sort=False).agg(
        episodes=("episode", "size"), collision_rate=("collided", "mean"),
        interventions_per_episode=("interventions", "mean"), mean_correction=("correction", "mean"),
        episode_return=("reward", "mean"), backbone_ms=("backbone_ms", "mean"), heads_ms=("heads_ms", "mean"),
        qp_ms=("qp_ms", "mean"),
    ).reset_index()  # fmt: skip
    table.to_csv(folder / "closed_loop.csv", index=False)
    (folder / "closed_loop.md").write_text(table.to_markdown(index=False, floatfmt=".3f") + "\n")
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, (split, part) in enumerate(table.groupby("split", sort=False)):
        x = np.arange(len(part)) + 0.4 * i
        ax.bar(x, 100 * part.collision_rate, width=0.4, label=split)
        ax.set_xticks(np.arange(len(part)) + 0.2, part["filter"], fontsize=8)
    ax.set_ylabel("collision rate (%)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "closed_loop.png", dpi=120)
    plt.close(fig)
    with mlflow.start_run(
        experiment_id=experiment_id("closed-loop"), run_name=spec.get("name", "closed-loop")
    ):
        for _, r in table.iterrows():
            prefix = f"{r['split']}.{r['filter']}"
            mlflow.log_metrics({f"{prefix}.collision_rate": r.collision_rate,
                                f"{prefix}.interventions": r.interventions_per_episode})  # fmt: skip
        for f in (
            "closed_loop.csv",
            "closed_loop.md",
            "closed_loop.png",
            "closed_loop_episodes.csv",
        ):
            mlflow.log_artifact(str(folder / f))
    log(table.to_string(index=False))
    log(f"[closed-loop] table in {folder}/closed_loop.md")
    return folder

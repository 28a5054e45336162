"""highway-env as the embedded data source, written in DeepAccident's layout.

Each scenario type (highway, merge, ...) plays a town. Five heading-aligned crops of one
ego-centred offscreen render play the cameras. ``collect`` is seeded, runs episodes in worker
processes, and resumes: a scenario counts as written once its meta file exists, and the meta file
is moved into place last.
"""

from __future__ import annotations

import json
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from lit_safety.data.collect_config import CollectConfig
from lit_safety.data.driver import DriverStyle, ReferenceDriver
from lit_safety.data.labels import DataError
from lit_safety.data.scenarios import COUNTERFACTUAL, DATASET_INFO, EGO
from lit_safety.data.simulator import (
    BOUNDS,
    Counterfactual,
    advance,
    label_frame,
)
from lit_safety.data.views import CAMERAS, object_lines, observe, view_grid
from lit_safety.locks import file_lock
from lit_safety.progress import progress_bar


def episode_seed(cfg: CollectConfig, scenario_type: str, episode: int) -> int:
    return cfg.seed * 1_000_003 + sum(map(ord, scenario_type)) * 10_007 + episode


def scenario_name(scenario_type: str, episode: int) -> str:
    return f"{scenario_type}_ep{episode:05d}"


def run_episode(cfg: CollectConfig, scenario_type: str, episode: int, staging: Path) -> dict:
    """Simulate one episode and write it under ``staging`` in the dataset layout.

    One function (61 lines): one simulation loop, whose per-step records are written together.
    """
    import torch
    from PIL import Image

    torch.set_num_threads(1)
    seed = episode_seed(cfg, scenario_type, episode)
    rng = np.random.default_rng(seed)
    env = cfg.start(scenario_type, seed)
    driver = ReferenceDriver(
        DriverStyle.sample(rng, cfg.aggressive_fraction, cfg.explore_rate),
        rng,
        1 / cfg.policy_hz,
        cfg.max_lateral_accel,
    )
    cf = Counterfactual() if cfg.labels == "counterfactual" else None
    grid = view_grid(cfg.view_size)
    name = scenario_name(scenario_type, episode)
    frames, crash_frame, collided_with = [], None, -1
    steps = int(cfg.seconds * cfg.policy_hz)
    t = 0
    while t < steps or (crash_frame is not None and t < crash_frame + cfg.after_crash_frames):
        ego, road = env.vehicle, env.road
        views = observe(env, grid, cfg.motion_trail)
        u = driver.act(ego, road)
        crashed = bool(ego.crashed)
        if crashed and crash_frame is None:
            crash_frame = t
        labels = label_frame(env, u, cf) if cf else None
        frames.append((views, u, crashed, object_lines(ego, road), labels))
        if crash_frame is not None and t >= crash_frame + cfg.after_crash_frames:
            break
        advance(env, u)
        if crash_frame is None and ego.crashed:
            collided_with = 0
        t += 1
    env.close()

    kind = f"{scenario_type}_{'accident' if crash_frame is not None else 'normal'}"
    ego_dir = staging / kind / EGO
    for i, (views, u, _, lines, _) in enumerate(frames):
        for cam, img in zip(CAMERAS, views, strict=True):
            d = ego_dir / cam / name
            d.mkdir(parents=True, exist_ok=True)
            Image.fromarray(img).save(d / f"{name}_{i:03d}.jpg", quality=92)
        d = ego_dir / "label" / name
        d.mkdir(parents=True, exist_ok=True)
        (d / f"{name}_{i:03d}.txt").write_text(f"{u[0]:.5f} {u[1]:.5f}\n" + "\n".join(lines) + "\n")
    (ego_dir / "collision").mkdir(parents=True, exist_ok=True)
    flags = "".join(f"{i} {int(f[2])}\n" for i, f in enumerate(frames))
    (ego_dir / "collision" / f"{name}.txt").write_text(flags)
    if cf:  # frame, action safe, state safe, what the recorded control runs into
        (ego_dir / COUNTERFACTUAL).mkdir(parents=True, exist_ok=True)
        rows = "".join(
            f"{i} {int(f[4][0])} {int(f[4][1])} {f[4][2] or '-'}\n" for i, f in enumerate(frames)
        )
        (ego_dir / COUNTERFACTUAL / f"{name}.txt").write_text(rows)
    (staging / kind / "meta").mkdir(parents=True, exist_ok=True)
    meta = f"clear noon {collided_with} {'car' if crash_frame is not None else -1} {len(frames)}\n"
    (staging / kind / "meta" / f"{name}.txt").write_text(meta)
    return {"scenario": name, "type": kind, "frames": len(frames), "crash_frame": crash_frame}


def _publish(staging: Path, out: Path) -> None:
    """Move a staged scenario into ``out``; its meta file goes last, marking it complete."""
    for kind in staging.iterdir():
        for sensor in (kind / EGO).iterdir():  # per-sensor folders, and the collision file
            for item in sensor.iterdir():
                dst = out / item.relative_to(staging)
                dst.parent.mkdir(parents=True, exist_ok=True)
                if dst.is_dir():
                    shutil.rmtree(dst)
                os.replace(item, dst)
    for meta in staging.glob("*/meta/*.txt"):
        dst = out / meta.relative_to(staging)
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(meta, dst)
    shutil.rmtree(staging, ignore_errors=True)


def split_of(episode: int, total: int, train: int, val: int) -> str:
    """The split of episode ``episode`` of a type collected ``total`` times: the test episodes
    first, then ``val`` val episodes, then ``train`` train episodes. Train is filled first, then
    val, and test gets the rest: a type collected fewer times than ``train`` is all train.

    Test first: a collection grown by k training episodes (``episodes_per_type`` and
    ``train_episodes`` both + k) adds k training scenes and keeps every val and test scenario,
    so the members of two training sizes are scored on the same scenarios (the control-matched
    frames among them are drawn again: their propensity model is fitted on train).
    """
    n_train = min(train, total)
    n_val = min(val, total - n_train)
    n_test = total - n_train - n_val
    return "test" if episode < n_test else "val" if episode < n_test + n_val else "train"


def write_split_files(out: Path, train: int, val: int) -> dict[str, int]:
    """List every finished scenario in train.txt, val.txt or test.txt by its episode number
    (``split_of``, over each scenario type's episodes).
    """
    lists: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    metas = [(m, *m.stem.rsplit("_ep", 1)) for m in sorted(out.glob("*/meta/*.txt"))]
    totals: dict[str, int] = {}  # episodes of each scenario type: its last one's number + 1
    for _, scenario_type, episode in metas:
        totals[scenario_type] = max(totals.get(scenario_type, 0), int(episode) + 1)
    for meta, scenario_type, episode in metas:
        split = split_of(int(episode), totals[scenario_type], train, val)
        lists[split].append(f"{meta.parent.parent.name} {meta.stem}\n")
    for split, lines in lists.items():
        tmp = out / f"{split}.txt.tmp"
        tmp.write_text("".join(lines))
        os.replace(tmp, out / f"{split}.txt")
    return {k: len(v) for k, v in lists.items()}


def _is_done(out: Path, scenario_type: str, name: str) -> bool:
    return any(
        (out / f"{scenario_type}_{k}" / "meta" / f"{name}.txt").exists()
        for k in ("accident", "normal")
    )


def _clear_partial(out: Path, scenario_type: str, name: str) -> None:
    for kind in (f"{scenario_type}_accident", f"{scenario_type}_normal"):
        ego = out / kind / EGO
        if not ego.is_dir():
            continue
        for sensor in ego.iterdir():
            target = sensor / name
            if target.is_dir():
                shutil.rmtree(target)
            elif (sensor / f"{name}.txt").exists():
                (sensor / f"{name}.txt").unlink()


def _job(args) -> dict:
    cfg, scenario_type, episode = args
    out = Path(cfg.out)
    staging = out / ".staging" / scenario_name(scenario_type, episode)
    shutil.rmtree(staging, ignore_errors=True)
    _clear_partial(out, scenario_type, scenario_name(scenario_type, episode))
    result = run_episode(cfg, scenario_type, episode, staging)
    _publish(staging, out)
    return result


def collect(cfg: CollectConfig, progress: bool = True) -> dict:
    """Collect ``episodes_per_type`` episodes of each scenario type; finished ones are kept.
    One collector per folder at a time (a second waits, then skips the finished episodes).
    """
    cfg.check()
    out = Path(cfg.out)
    with file_lock(out.parent / f".{out.name}.collect.lock", what=f"the dataset {out}"):
        return _collect(cfg, out, progress)


def _collect(cfg: CollectConfig, out: Path, progress: bool) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    info_path = out / DATASET_INFO
    info = {
        "name": out.name,
        "source": "highway-env",
        "cameras": list(CAMERAS),
        "image_ext": "jpg",
        "control": ["acceleration [m/s^2]", "steering [rad]"],
        "control_bounds": [BOUNDS[0].tolist(), BOUNDS[1].tolist()],
        "dt": 1 / cfg.policy_hz,
        "settings": cfg.settings(),
    }
    if info_path.exists():
        old = json.loads(info_path.read_text())
        if old.get("settings") != info["settings"]:
            raise DataError(
                f"{info_path}: this folder holds a collection made with other settings "
                f"({old.get('settings')}); choose another output folder or delete it"
            )
    else:
        tmp = info_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(info, indent=2))
        os.replace(tmp, info_path)
    todo = [
        (cfg, t, e)
        for t in cfg.scenario_types
        for e in range(cfg.episodes_per_type)
        if not _is_done(out, t, scenario_name(t, e))
    ]
    total = len(cfg.scenario_types) * cfg.episodes_per_type
    bar = progress_bar(
        total=total, initial=total - len(todo), desc="collect", unit="ep", disable=not progress
    )
    results = []
    if cfg.workers > 1 and len(todo) > 1:
        with ProcessPoolExecutor(cfg.workers, mp_context=get_context("spawn")) as pool:
            for r in pool.map(_job, todo):
                results.append(r)
                bar.update()
    else:
        for job in todo:
            results.append(_job(job))
            bar.update()
    bar.close()
    shutil.rmtree(out / ".staging", ignore_errors=True)
    write_split_files(out, cfg.train_episodes, cfg.val_episodes)
    crashes = sum(r["crash_frame"] is not None for r in results)
    return {"new_episodes": len(results), "new_crashes": crashes, "total_episodes": total}

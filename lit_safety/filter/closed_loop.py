"""Closed-loop evaluation in highway-env: the reference driver behind each filter, and every way
an episode fails.

An episode fails if the ego collides, leaves the road (highway-env's on-road test), or stalls
(travels less than ``stall_fraction`` of what the unfiltered car travels on the same seed). Each
filter faces the same seeded episodes, so every comparison is paired. Besides the learned filters,
the same table holds the baselines that could beat them:

- ``none``: the reference driver alone;
- ``no-accel``: no perception, never accelerate;
- ``random-brake``: no perception, full braking at a random fraction of steps; ``rate: match:F``
  matches filter F's intervention rate; ``correction: recovery`` hands the car to the labels'
  recovery policy instead of braking, at random (``policies.intervene``);
- ``control-risk``: no perception, learned: full braking where gradient boosting on the last
  controls calls u_ref risky (``rate``, or ``match:F``, sets how often on the training frames);
- ``objects-risk``: perfect perception, learned: the same learner given the scene's objects too;
- ``oracle``: the simulator's counterfactual check of u_ref, and the closest safe candidate where
  it fails: the best any perception could do;
- ``oracle-brake``: the same check, but full braking where it fails: a brake-only filter's best
  (``correction: recovery``: the recovery policy where it fails).

The learned filters see what training saw: the collector's camera views, each member's backbone
(its weights checked against the embedding store), the state encoder over the last T frames,
then the QP.

    lit-safety closed-loop --spec sweeps/closed-loop-demo.yaml
"""

from __future__ import annotations

import hashlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch

from lit_safety.data.collect_config import CollectConfig, replay_settings
from lit_safety.data.driver import DriverStyle, ReferenceDriver
from lit_safety.data.simulator import (
    BOUNDS,
    Counterfactual,
    advance,
    failed,
    rollout,
)
from lit_safety.data.views import observe, view_grid
from lit_safety.filter.closed_loop_report import write_results
from lit_safety.filter.closed_loop_spec import ClosedLoopSpec, load_spec
from lit_safety.filter.filter_spec import FilterSpec
from lit_safety.filter.operating_point import set_operating_points
from lit_safety.filter.policies import build_policies
from lit_safety.filter.policy import RISK_KINDS, Policy
from lit_safety.filter.risk_baselines import risk_baseline_data


def at_corner(u: np.ndarray, tol: float = 1e-6) -> bool:
    lo, hi = BOUNDS
    return bool(np.all((np.abs(u - lo) < tol) | (np.abs(u - hi) < tol)))


def run_episode(
    env,
    driver,
    policy: Policy,
    steps: int,
    cf: Counterfactual,
    grid,
    trail=(),
    rollouts: dict | None = None,
) -> dict:
    """One episode of ``policy`` in front of ``driver``; ends at a collision.

    ``rollouts``: the verdicts on u_ref of the episode's other filters, by the controls applied
    so far. The simulation is deterministic in its seed and those controls, so a filter that has
    applied the same ones stands in the same scene, and u_ref's 2 s rollout (most of a step's
    cost) is read, not run again: every filter starts alike, and many act alike for a while.
    """
    rollouts = {} if rollouts is None else rollouts
    applied = hashlib.blake2b(digest_size=16)  # the controls applied so far
    c = {
        "interventions": 0,
        "false_interventions": 0,
        "ref_safe_steps": 0,
        "corner_steps": 0,
        "fallback_steps": 0,
        "off_road_steps": 0,
    }
    corrections, reward, progress, t = [], 0.0, 0.0, 0
    off_road = collided = False
    dt = 1 / env.unwrapped.config["policy_frequency"]
    while t < steps:
        t += 1
        ego = env.unwrapped.vehicle
        views = observe(env, grid, trail) if policy.needs_views else None
        u_ref = driver.act(ego, env.unwrapped.road)
        key = (applied.digest(), np.asarray(u_ref, float).tobytes())
        if key not in rollouts:
            rollouts[key] = rollout(env, u_ref, cf) is None
        ref_safe = rollouts[key]
        step = policy.act(env, views, u_ref, ref_safe)
        applied.update(np.asarray(step.u, float).tobytes())
        c["interventions"] += step.intervened
        c["false_interventions"] += step.intervened and ref_safe
        c["ref_safe_steps"] += ref_safe
        c["corner_steps"] += at_corner(step.u)
        c["fallback_steps"] += step.status == "infeasible"
        corrections.append(float(np.linalg.norm(step.u - u_ref)))
        advance(env, step.u)
        progress += abs(ego.speed) * dt
        reward += float(np.clip(ego.speed / 30.0, 0, 1))
        why = failed(ego)
        if why == "off_road":
            off_road = True
            c["off_road_steps"] += 1
        if why == "collision":
            collided = True
            break
    timing = getattr(policy, "timing", np.zeros(3)) / max(t, 1)
    return {
        **c,
        "collided": collided,
        "off_road": off_road,
        "steps": t,
        "progress": progress,
        "correction": float(np.mean(corrections)),
        "reward": reward,
        "backbone_ms": 1000 * timing[0],
        "heads_ms": 1000 * timing[1],
        "qp_ms": 1000 * timing[2],
    }


@dataclass
class Setting:
    """What every worker needs to rebuild the same episodes and filters."""

    spec: ClosedLoopSpec
    collect: dict
    steps: int
    filters: list[FilterSpec] = field(default_factory=list)


_WORKER: dict = {}


def _init_worker(setting: Setting, rates: dict[str, dict[str, float]]) -> None:
    """A worker's filters. What fails here (a backbone without weights, a pool not found) is
    raised by its first episode instead: an initializer's error only breaks the pool, and the
    user would read a traceback where a one-line error is due.
    """
    torch.set_num_threads(1)
    _WORKER.clear()
    try:
        _WORKER.update(
            setting=setting, policies=build_policies(setting.spec, setting.filters, rates)
        )
    except Exception as e:  # noqa: BLE001 (re-raised by _episode_job, in the parent's call)
        _WORKER["error"] = e


def _episode_job(job: tuple) -> list[dict]:
    if "error" in _WORKER:
        raise _WORKER["error"]
    split, stype, ep, seed = job
    setting: Setting = _WORKER["setting"]
    cfg = CollectConfig(**setting.collect)
    grid, cf, rows = view_grid(cfg.view_size), Counterfactual(), []
    rollouts: dict = {}  # u_ref's verdicts, shared by the episode's filters (``run_episode``)
    for name, policy in _WORKER["policies"].items():
        rng = np.random.default_rng(seed)
        env = cfg.start(stype, seed)
        style = DriverStyle.sample(rng, cfg.aggressive_fraction, cfg.explore_rate)
        driver = ReferenceDriver(style, rng, 1 / cfg.policy_hz, cfg.max_lateral_accel)
        policy.reset(seed, split=split, steps=setting.steps, episode=(stype, ep))
        stats = run_episode(
            env, driver, policy, setting.steps, cf, grid, cfg.motion_trail, rollouts
        )
        env.close()
        rows.append(
            {
                "filter": name,
                "scenario_type": stype,
                "split": split,
                "episode": ep,
                "seed": seed,
                "normal_driver": not style.aggressive,
                **stats,
            }
        )
    return rows


def _run(setting: Setting, jobs: list, rates: dict, workers: int, log) -> list[dict]:
    rows: list[dict] = []
    if workers <= 1:
        _init_worker(setting, rates)
        for i, job in enumerate(jobs):
            rows += _episode_job(job)
            log(f"[closed-loop] {i + 1}/{len(jobs)} episodes", flush=True)
        return rows
    ctx = get_context("spawn")
    with ProcessPoolExecutor(
        workers, ctx, initializer=_init_worker, initargs=(setting, rates)
    ) as pool:
        for i, part in enumerate(pool.map(_episode_job, jobs)):
            rows += part
            if (i + 1) % 10 == 0 or i + 1 == len(jobs):
                log(
                    f"[closed-loop] {i + 1}/{len(jobs)} episodes x {len(setting.filters)} filters",
                    flush=True,
                )
    return rows


def matched_rates(target_rows: list[dict]) -> dict[str, float]:
    """A target filter's intervention rate on each split and over all its steps."""

    def rate(rows):
        return sum(r["interventions"] for r in rows) / max(1, sum(r["steps"] for r in rows))

    splits = sorted({r["split"] for r in target_rows})
    return {
        **{s: rate([r for r in target_rows if r["split"] == s]) for s in splits},
        "all": rate(target_rows),
    }


def evaluate(spec_path: str, log=print) -> Path:
    """Run every filter of a spec on the same seeded episodes; write the tables and tests."""
    spec = load_spec(spec_path)
    data = Path(spec.data)
    for kind in {f.aggregation for f in spec.filters} & set(RISK_KINDS):
        risk_baseline_data(data, kind)  # its labels checked here, not in a worker
    set_operating_points(spec.filters, spec.data, log)  # margin: rate:q, once, before the workers
    collect = replay_settings(data)
    seconds = spec.seconds if spec.seconds is not None else collect.get("seconds", 8)
    steps = int(float(seconds) * collect.get("policy_hz", 5))
    jobs = [
        (split, stype, ep, spec.seed + 1000 * sum(map(ord, stype)) + ep)
        for split, types in spec.scenario_types.items()
        for stype in types
        for ep in range(spec.episodes)
    ]
    matched = [f for f in spec.filters if f.match_target]
    first = [f for f in spec.filters if f not in matched]
    workers = spec.workers
    rows = _run(Setting(spec, collect, steps, first), jobs, {}, workers, log)
    if matched:  # the matched baselines need their targets' intervention rates, per split
        rates = {}
        for f in matched:
            target = [r for r in rows if r["filter"] == f.match_target]
            rates[f.name] = matched_rates(target)
            shown = ", ".join(f"{k} {v:.3f}" for k, v in rates[f.name].items())
            log(
                f"[closed-loop] {f.name}: intervening at {shown} of steps ({f.rate})",
                flush=True,
            )
        rows += _run(Setting(spec, collect, steps, matched), jobs, rates, workers, log)
    return write_results(spec, rows, log)

"""The filters of the closed loop: the learned ones and the baselines that could beat them.

Each is a ``Policy`` between the reference driver and the car: given the scene, the camera views
and u_ref (with the simulator's verdict on it, which only the oracle may read), it returns the
control that drives.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lit_safety.aggregators import aggregator_names, create_aggregator
from lit_safety.config import ConfigError
from lit_safety.data.simulator import BOUNDS, Counterfactual, safe_alternative
from lit_safety.ensembles.spec import resolve
from lit_safety.filter.embedder import OnlineEmbedder
from lit_safety.filter.safety_filter import ALIASES, SafetyFilter
from lit_safety.members import client, load_member

BASELINES = ("none", "no-accel", "random-brake", "oracle")


class SpecError(ConfigError):
    """A closed-loop spec that cannot run; raised before any episode."""


@dataclass
class Step:
    u: np.ndarray
    intervened: bool = False
    status: str = "unconstrained"


class Policy:
    """A filter between the reference driver and the car."""

    needs_views = False

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed + 7)

    def act(self, env, views, u_ref: np.ndarray, ref_safe: bool) -> Step:
        return Step(u_ref)


class NoAccel(Policy):
    def act(self, env, views, u_ref, ref_safe):
        return Step(np.array([min(u_ref[0], 0.0), u_ref[1]]), u_ref[0] > 0)


class RandomBrake(Policy):
    def __init__(self, rate: float):
        self.rate = rate

    def act(self, env, views, u_ref, ref_safe):
        if self.rng.random() < self.rate:
            return Step(np.array([BOUNDS[0][0], u_ref[1]]), True)
        return Step(u_ref)


class Oracle(Policy):
    def __init__(self, cf: Counterfactual):
        self.cf = cf

    def act(self, env, views, u_ref, ref_safe):
        if ref_safe:
            return Step(u_ref)
        alt = safe_alternative(env, u_ref, self.cf)
        if alt is None:
            return Step(np.array([BOUNDS[0][0], u_ref[1]]), True, "infeasible")
        return Step(alt, True, "optimal")


class Learned(Policy):
    """A SafetyFilter over members, with the online embedding of the current views."""

    needs_views = True

    def __init__(self, flt, embedder, window: int):
        self.flt, self.embedder, self.window = flt, embedder, window

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self.history: deque = deque(maxlen=self.window)
        self.controls: deque = deque(maxlen=self.window)
        self.timing = np.zeros(3)

    def act(self, env, views, u_ref, ref_safe):
        t0 = time.perf_counter()
        self.history.append(self.embedder(views))
        t1 = time.perf_counter()
        past = [*self.controls, u_ref][-len(self.history) :]  # the last entry is not read
        batch = {"embeddings": {k: torch.stack([h[k] for h in self.history])[None] for k in self.history[0]},
                 "controls": torch.tensor(np.array(past), dtype=torch.float32)[None]}  # fmt: skip
        h = self.flt.heads(batch)
        t2 = time.perf_counter()
        r = self.flt.filter(h.a, h.b, u_ref[None])
        self.timing += (t1 - t0, t2 - t1, time.perf_counter() - t2)
        self.controls.append(r.u[0])
        return Step(r.u[0], bool(r.intervened[0]), r.status[0])


def filter_kinds() -> list[str]:
    """Every ``aggregation`` a closed-loop filter may name: the baselines, then the registry's."""
    return [*BASELINES, *ALIASES, *aggregator_names()]


def learned_aggregator(f: dict, keys: list[str]):
    """The registry's aggregator for a learned filter of the spec.

    ``weighted`` takes ``weights`` (one per member, for example a fitted ensemble's);
    ``consensus`` takes ``consensus: {m1: key, m2: key[, unsafe_acc: {key: accuracy}]}`` with
    member keys ``name:version``, and M3 is the majority of every member of the filter.
    """
    kind = ALIASES.get(f["aggregation"], f["aggregation"])
    if kind == "weighted":
        if len(f.get("weights") or []) != len(keys):
            raise SpecError(f"filter {f['name']}: weighted needs {len(keys)} weights (one per member "
                            f"{keys}), got {f.get('weights')}")  # fmt: skip
        return create_aggregator("weighted", weights=f["weights"])
    if kind == "consensus":
        c = f.get("consensus") or {}
        missing = [k for k in (c.get("m1"), c.get("m2")) if k not in keys]
        if missing:
            raise SpecError(f"filter {f['name']}: consensus m1 and m2 must be member keys of the "
                            f"filter ({keys}); not found: {missing}")  # fmt: skip
        return create_aggregator("consensus", m1=c["m1"], m2=c["m2"], m3=keys,
                                 unsafe_acc=c.get("unsafe_acc"))  # fmt: skip
    return create_aggregator(kind)


def check_one_split(name: str, refs) -> None:
    """The members of one filter were trained on one split (their ``split_hash`` tags agree)."""
    by_split: dict[str, list[str]] = {}
    for r in refs:
        if r.split_hash:
            by_split.setdefault(r.split_hash, []).append(r.key)
    if len(by_split) > 1:
        found = "; ".join(f"{h}: {', '.join(keys)}" for h, keys in by_split.items())
        raise SpecError(f"filter {name}: its members were trained on different splits ({found})")


def build_policies(spec, filters: list[dict], rates: dict[str, float]) -> dict[str, Policy]:
    """Every filter of ``filters`` by name; ``rates`` gives matched random-braking rates."""
    out: dict[str, Policy] = {}
    data = Path(spec.data)
    for f in filters:
        kind = f.get("aggregation", "none")
        if kind == "none":
            out[f["name"]] = Policy()
        elif kind == "no-accel":
            out[f["name"]] = NoAccel()
        elif kind == "random-brake":
            rate = rates[f["name"]] if f["name"] in rates else float(f.get("rate", 0.1))
            out[f["name"]] = RandomBrake(rate)
        elif kind == "oracle":
            out[f["name"]] = Oracle(Counterfactual())
        else:
            refs = [r for sel in f["members"] for r in resolve(sel, client())]
            if not refs:
                raise SpecError(f"filter {f['name']} resolves to no registered members")
            refs = refs[:1] if kind == "member" else refs
            check_one_split(f["name"], refs)
            models = [load_member(r.name, version=r.version)[0] for r in refs]
            flt = SafetyFilter(models, BOUNDS, learned_aggregator(f, [r.key for r in refs]),
                               f.get("solver", "auto"), keys=[r.key for r in refs],
                               fallback=f.get("fallback", spec.fallback),
                               metric=f.get("metric", spec.metric))  # fmt: skip
            out[f["name"]] = Learned(flt, OnlineEmbedder(models, data), spec.window)
    return out

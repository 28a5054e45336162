"""The filters of the closed loop: the learned ones and the baselines that could beat them.

Each is a ``Policy`` between the reference driver and the car: given the scene, the camera views
and u_ref (with the simulator's verdict on it, which only the oracle may read), it returns the
control that drives.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from lit_safety.data.simulator import (
    BOUNDS,
    Counterfactual,
    rollout,
    safe_alternative,
)
from lit_safety.ensembles.registered import load_ensemble
from lit_safety.filter.closed_loop_spec import ClosedLoopSpec
from lit_safety.filter.embedder import OnlineEmbedder
from lit_safety.filter.filter_spec import FilterSpec
from lit_safety.filter.operating_point import filter_members
from lit_safety.filter.policy import (
    ENSEMBLE,
    RISK_KINDS,
    SCENE_CORRECTIONS,
    Policy,
    Step,
    brake,
    intervene,
)
from lit_safety.filter.risk_baselines import RiskBaseline, fit_risk_baseline
from lit_safety.filter.safety_filter import SafetyFilter
from lit_safety.filter.wrapper import OnlineFilter


class NoAccel(Policy):
    def act(self, env, views, u_ref, ref_safe):
        return Step(np.array([min(u_ref[0], 0.0), u_ref[1]]), u_ref[0] > 0)


def braking_count(q: float, index: int, phase: float) -> int:
    """Episode ``index``'s share of q braking steps an episode: floor(q (i + 1) + φ) −
    floor(q i + φ). Over episodes 0..N−1 they sum to floor(q N + φ), within one step of q N,
    and each is floor(q) or ceil(q).
    """
    return int(np.floor(q * (index + 1) + phase) - np.floor(q * index + phase))


class RandomBrake(Policy):
    """No perception: an intervention (``correction``) at a random fraction ``rate`` of steps.

    ``rate``: one number, or one per split (``{"ind": .., "ood": ..}``, a matched filter's own
    rate on each). Its steps are drawn without replacement from a stream of this baseline's own
    (its ``name`` and the episode's seed): a Bernoulli draw per step let the realised rate drift
    from the target by up to a point of failures, the size of the effects under test, and
    baselines that shared one stream drifted together. How many: the episodes of a scenario
    type share q = rate × planned steps between them exactly, floor(q) or ceil(q) each
    (``braking_count``). Rounding each episode's q on its own put the rate on a grid of
    1 / planned steps: 0.087 of 40 steps became 3, a rate of 0.075.
    """

    def __init__(self, rate: float | dict[str, float], correction: str = "brake", name: str = ""):
        self.rate, self.correction, self.name = rate, correction, name

    def rate_for(self, split: str | None) -> float:
        if isinstance(self.rate, dict):
            return float(self.rate.get(split, self.rate.get("all", 0.0)))
        return float(self.rate)

    def start(self) -> None:
        split, steps, episode = self.split, self.steps, self.episode
        self.rng = np.random.default_rng([self.seed, zlib.crc32(self.name.encode())])
        self.t, rate = 0, self.rate_for(split)
        planned = steps if steps is not None else 0
        q = round(rate * planned, 9)  # 0.15 x 40 is 6, not 6.000000000000001
        if episode is None:  # alone: unbiased, floor(q) or ceil(q) at random
            phase = self.rng.random()
            count = braking_count(q, 0, phase)
        else:  # one phase for the scenario type's episodes, so that their counts sum to its q
            stype, index = episode
            key = zlib.crc32(f"{self.name}/{split}/{stype}".encode())
            phase = np.random.default_rng(key).random()
            count = braking_count(q, index, phase)
        count = min(planned, count)
        self.braking_steps = set(self.rng.choice(planned, count, replace=False).tolist())
        self.per_step = None if steps is not None else rate  # no plan: a draw per step

    def act(self, env, views, u_ref, ref_safe):
        t, self.t = self.t, self.t + 1
        hit = (
            self.rng.random() < self.per_step
            if self.per_step is not None
            else t in self.braking_steps
        )
        if hit:
            return intervene(env, u_ref, self.correction)
        return Step(u_ref)


class Oracle(Policy):
    """The simulator's check of u_ref, and the closest safe candidate where it fails: the best
    any perception could do. ``horizon_s``: check u_ref held that long itself (one more rollout
    a step), not the spec's verdict at the labels' horizon.
    """

    def __init__(self, horizon_s: float | None = None):
        self.own_verdict = horizon_s is not None
        self.cf = (
            Counterfactual(horizon_s=float(horizon_s)) if self.own_verdict else Counterfactual()
        )

    def safe(self, env, u_ref, ref_safe: bool) -> bool:
        """The spec's verdict on u_ref, or this oracle's own at its horizon."""
        return rollout(env, u_ref, self.cf) is None if self.own_verdict else ref_safe

    def act(self, env, views, u_ref, ref_safe):
        if self.safe(env, u_ref, ref_safe):
            return Step(u_ref)
        alt = safe_alternative(env, u_ref, self.cf)
        if alt is None:
            return brake(u_ref, "infeasible")
        return Step(alt, True, "optimal")


class OracleBrake(Oracle):
    """Perfect perception that can only brake: full braking, the driver's steering, exactly
    where the simulator calls u_ref unsafe. What a brake-only filter could do at best; with
    ``correction: recovery``, what a filter handing the car to the recovery policy could.
    """

    def __init__(self, horizon_s: float | None = None, correction: str = "brake"):
        super().__init__(horizon_s)
        self.correction = correction

    def act(self, env, views, u_ref, ref_safe):
        if self.safe(env, u_ref, ref_safe):
            return Step(np.asarray(u_ref, float))
        return intervene(env, u_ref, self.correction)


class Learned(Policy):
    """A SafetyFilter over members, behind the same ``OnlineFilter`` as ``SafetyFilterWrapper``."""

    needs_views = True

    def __init__(self, flt, embedder, window: int, correction: str = "qp"):
        """``correction: recovery`` (or ``recovery-brake``): where the filter intervenes, the
        recovery policy drives (``intervene``).
        """
        self.online = OnlineFilter(flt, embedder, window)
        self.handover = correction if correction in SCENE_CORRECTIONS else None

    @property
    def timing(self) -> np.ndarray:
        return self.online.timing

    def start(self) -> None:
        self.online.reset()

    def act(self, env, views, u_ref, ref_safe):
        u, info = self.online(views, u_ref)
        if self.handover and info["intervened"]:
            step = intervene(env, u_ref, self.handover, info["status"])
            self.online.applied(step.u)
            return step
        return Step(u, info["intervened"], info["status"])


def qp_settings(f: FilterSpec, spec: ClosedLoopSpec) -> dict:
    """A learned filter's QP: its own solver, fallback and metric, else the spec's; its margin
    (the operating point: rows ask a·u + b >= margin), 0 unless it names one; its correction
    (``qp`` unless it names ``brake``; the scene's corrections are the policy's, so the QP's
    is ``qp``).
    """
    correction = f.chosen_correction
    return {
        "solver": f.solver,
        "fallback": f.fallback if f.fallback is not None else spec.fallback,
        "metric": f.metric if f.metric is not None else spec.metric,
        "margin": f.margin,
        "correction": "qp" if correction in SCENE_CORRECTIONS else correction,
    }


def pooled_rate(rate: dict[str, float] | float) -> float:
    """One rate over every split: a learned baseline's threshold is set on training frames,
    which are of one distribution, so it takes the target's rate over all its steps.
    """
    return float(rate["all"]) if isinstance(rate, dict) else float(rate)


def build_policies(
    spec: ClosedLoopSpec, filters: list[FilterSpec], rates: dict[str, dict[str, float]]
) -> dict[str, Policy]:
    """Every filter of ``filters`` by name; ``rates`` gives matched random-braking rates."""
    out: dict[str, Policy] = {}
    data = Path(spec.data)
    for f in filters:
        kind = f.aggregation
        if kind == "none":
            out[f.name] = Policy()
        elif kind == "no-accel":
            out[f.name] = NoAccel()
        elif kind == "random-brake":
            out[f.name] = RandomBrake(f.braking_rate(rates), f.chosen_correction, f.name)
        elif kind in RISK_KINDS:
            out[f.name] = RiskBaseline(
                *fit_risk_baseline(data, kind=kind),
                pooled_rate(f.braking_rate(rates)),
                f.chosen_correction,
                objects=kind == "objects-risk",
            )
        elif kind == "oracle":
            out[f.name] = Oracle(f.horizon_s)
        elif kind == "oracle-brake":
            out[f.name] = OracleBrake(f.horizon_s, f.chosen_correction)
        elif kind == ENSEMBLE:
            ensemble = load_ensemble(**f.ensemble.selector())[0]
            flt = ensemble.safety_filter(**qp_settings(f, spec), bounds=BOUNDS)
            models = ensemble.models
        else:
            refs, models = filter_members(f)
            keys = [r.key for r in refs]
            flt = SafetyFilter(
                models, BOUNDS, f.aggregator(keys), keys=keys, **qp_settings(f, spec)
            )
        if not f.is_baseline:  # a learned filter: a member, an aggregation or an ensemble
            online = OnlineEmbedder(models, data)
            out[f.name] = Learned(flt, online, spec.window, f.chosen_correction)
    return out

"""The interface of a closed-loop filter: what a ``Policy`` returns each step, the kinds of
filter a spec may name, and the errors a spec raises.

Below ``filter_spec`` (a filter of the spec, typed), ``policies`` (the filters themselves),
``operating_point`` and ``risk_baselines``, which all build on it: imports run one way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lit_safety.aggregators import aggregator_names
from lit_safety.config import ConfigError
from lit_safety.data.simulator import BOUNDS, recovery_control
from lit_safety.filter.safety_filter import ALIASES

# the oracles read the simulator's verdict: no filter is tested against them
ORACLES = ("oracle", "oracle-brake")
# the learned baselines: the report's control-only and objects-gbm learners (``risk_baselines``)
RISK_KINDS = ("control-risk", "objects-risk")
BASELINES = ("none", "no-accel", "random-brake", *RISK_KINDS, *ORACLES)
ENSEMBLE = "ensemble"  # a registered ensemble: {ensemble: {model: ensemble-<spec>, alias: A}}
# what an intervention may send, by filter kind (a filter's ``correction:``; the first is the
# default): the QP's control, full braking, or the labels' recovery policy, alone or with full
# braking (``intervene``); the last two need the scene, so the policy sends them, not the QP
SCENE_CORRECTIONS = ("recovery", "recovery-brake")
BASELINE_CORRECTIONS = dict.fromkeys(
    ("random-brake", "oracle-brake", *RISK_KINDS), ("brake", *SCENE_CORRECTIONS)
)
LEARNED_CORRECTIONS = ("qp", "brake", *SCENE_CORRECTIONS)


def corrections_of(kind: str) -> tuple[str, ...]:
    """The corrections a filter of ``aggregation`` ``kind`` may name; () where it names none."""
    if kind in BASELINE_CORRECTIONS:
        return BASELINE_CORRECTIONS[kind]
    return () if kind in BASELINES else LEARNED_CORRECTIONS


def filter_kinds() -> list[str]:
    """Every ``aggregation`` a closed-loop filter may name: the baselines, then the registry's."""
    return [*BASELINES, ENSEMBLE, *ALIASES, *aggregator_names()]


class SpecError(ConfigError):
    """A closed-loop spec that cannot run; raised before any episode."""


@dataclass
class Step:
    u: np.ndarray
    intervened: bool = False
    status: str = "unconstrained"


def brake(u_ref: np.ndarray, status: str = "unconstrained") -> Step:
    """The braking baselines' intervention: full braking, the driver's steering."""
    return Step(np.array([BOUNDS[0][0], u_ref[1]]), True, status)


def intervene(env, u_ref: np.ndarray, correction: str, status: str = "unconstrained") -> Step:
    """What an intervention sends (a filter's ``correction:``): ``brake``; ``recovery``, the
    labels' own recovery policy (follow the closest lane, keep the speed, IDM braking for the
    car ahead), the fallback the counterfactual check trusts after u_ref; or ``recovery-brake``,
    that policy's steering back to the lane with full braking.
    """
    if correction in SCENE_CORRECTIONS:
        e = env.unwrapped
        u = recovery_control(e.vehicle, e.road)
        return brake(u, status) if correction == "recovery-brake" else Step(u, True, status)
    return brake(u_ref, status)


class Policy:
    """A filter between the reference driver and the car."""

    needs_views = False

    def reset(
        self,
        seed: int,
        split: str | None = None,
        steps: int | None = None,
        episode: tuple[str, int] | None = None,
    ) -> None:
        """Before an episode: its seed, its split (``ind``, ``ood``), its planned steps and
        where it stands in the run (its scenario type and its index among that type's episodes).
        A policy with state of its own sets it up in ``start``, which reads these.
        """
        self.seed, self.split, self.steps, self.episode = seed, split, steps, episode
        self.rng = np.random.default_rng(seed + 7)
        self.start()

    def start(self) -> None:
        """Per-episode state, set up after ``reset`` has stored the episode's facts."""

    def act(self, env, views, u_ref: np.ndarray, ref_safe: bool) -> Step:
        return Step(u_ref)

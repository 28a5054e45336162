"""The learned baselines of the closed loop: intervening where a strong learner foretells risk
from the controls alone (``control-risk``), or from the controls and perfect perception
(``objects-risk``: the simulator's objects, as the label files write them). A vision filter must
beat the first. The second is what a learner makes of ground truth where the cameras would be:
what separates it from the oracles is the learning (the labels, the learner), not perception.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from lit_safety.data.matching import HISTORY, control_history
from lit_safety.data.objects import lines_objects
from lit_safety.data.scenarios import read_scenarios
from lit_safety.data.views import object_lines
from lit_safety.ensembles.baselines import LEARNER, NAME, OBJECTS_NAME, features, true_proba
from lit_safety.filter.policy import RISK_KINDS, Policy, SpecError, Step, intervene
from lit_safety.gradient_boosting import fit

# a closed-loop kind -> the report baseline whose learner and features it uses
BASELINE_OF = dict(zip(RISK_KINDS, (NAME, OBJECTS_NAME), strict=True))


class RiskBaseline(Policy):
    """A learned baseline: the report's gradient boosting (``baselines.LEARNER``) fitted on every
    training frame, intervening (``correction``; full braking by default) where its P(unsafe)
    is in the top ``rate`` of the training frames' (``rate: match:F``: filter F's intervention
    rate). With ``objects``, the learner also reads the live scene's object lines.
    """

    def __init__(
        self,
        model,
        train_risk: np.ndarray,
        rate: float,
        correction: str = "brake",
        objects: bool = False,
    ):
        self.model, self.correction, self.objects = model, correction, objects
        self.threshold = float(np.quantile(train_risk, 1 - rate)) if rate > 0 else np.inf
        self.applied: list[np.ndarray] = []

    def start(self) -> None:
        self.applied = []

    def risk(self, u_ref: np.ndarray, env=None) -> float:
        """P(unsafe) of u_ref after the controls this episode applied, newest last (and, with
        ``objects``, in ``env``'s scene).
        """
        controls = np.array([*self.applied[-(HISTORY - 1) :], u_ref], dtype=float)
        x = control_history(controls, np.zeros(len(controls)))[-1:]
        if self.objects:
            x = np.concatenate([x, scene_objects(env)[None]], axis=1)
        return float(true_proba(self.model, x)[0])

    def act(self, env, views, u_ref, ref_safe):
        risky = self.risk(u_ref, env) > self.threshold
        step = intervene(env, u_ref, self.correction) if risky else Step(np.asarray(u_ref, float))
        self.applied.append(step.u)
        return step


def scene_objects(env) -> np.ndarray:
    """The object features of the live scene, read through the lines a label file would hold."""
    e = env.unwrapped
    return lines_objects(object_lines(e.vehicle, e.road)).astype(np.float64)


@functools.lru_cache(maxsize=2)
def _scenarios(data: str):
    """A dataset's index, read once per process: each learned baseline of a closed loop, and the
    parent's check of their labels, read the same one (3 s for the demo's 15k frames).
    """
    return read_scenarios(data)


def risk_baseline_data(data: Path, kind: str = "control-risk"):
    """(features, unsafe, training rows) of a dataset for a learned baseline of ``kind``:
    u_{t-4..t},
    and for ``objects-risk`` every frame's object lines too. A ``SpecError`` where its labels
    cannot fit the learner; the closed loop calls it before any episode.
    """
    s = _scenarios(str(data))
    f = s.frames
    if "action_safe" not in f or f.action_safe.isna().any():
        raise SpecError(f"{data}: {kind} needs per-frame action labels (counterfactual)")
    train = (f.split == "train").to_numpy()
    unsafe = ~f.action_safe.to_numpy(bool)
    if len(np.unique(unsafe[train])) < 2:
        raise SpecError(f"{data}: {kind} needs safe and unsafe training frames; one class only")
    return features(s, BASELINE_OF[kind]), unsafe, train  # the report baseline's own inputs


def fit_risk_baseline(data: Path, seed: int = 0, kind: str = "control-risk"):
    """(model, its P(unsafe) on the training frames) from a dataset's per-frame action labels."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    x, unsafe, train = risk_baseline_data(data, kind)
    model = HistGradientBoostingClassifier(**LEARNER, random_state=seed)
    fit(model, x[train], unsafe[train])
    return model, true_proba(model, x[train])

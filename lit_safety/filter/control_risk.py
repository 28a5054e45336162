"""The no-perception learned baseline of the closed loop: braking where the controls alone
foretell risk. A vision filter must beat what the report's control-only learner sees.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lit_safety.data.matching import HISTORY, control_history
from lit_safety.ensembles.baselines import LEARNER, true_proba
from lit_safety.filter.policies import Policy, SpecError, Step, brake


class ControlRisk(Policy):
    """No perception, but learned: the report's control-only learner (gradient boosting on
    u_{t-4..t}, ``baselines.LEARNER``) fitted on every training frame, braking fully where its
    P(unsafe) is in the top ``rate`` of the training frames' (``rate: match:F``: filter F's
    intervention rate). A vision filter must beat what the controls alone foretell.
    """

    def __init__(self, model, train_risk: np.ndarray, rate: float):
        self.model = model
        self.threshold = float(np.quantile(train_risk, 1 - rate)) if rate > 0 else np.inf
        self.applied: list[np.ndarray] = []

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self.applied = []

    def risk(self, u_ref: np.ndarray) -> float:
        """P(unsafe) of u_ref after the controls this episode applied, newest last."""
        controls = np.array([*self.applied[-(HISTORY - 1) :], u_ref], dtype=float)
        x = control_history(controls, np.zeros(len(controls)))[-1:]
        return float(true_proba(self.model, x)[0])

    def act(self, env, views, u_ref, ref_safe):
        risky = self.risk(u_ref) > self.threshold
        step = brake(u_ref) if risky else Step(np.asarray(u_ref, float))
        self.applied.append(step.u)
        return step


def control_risk_data(data: Path):
    """(u_{t-4..t} features, unsafe, training rows) of a dataset; a ``SpecError`` where its
    labels cannot fit the learner. The closed loop calls it before any episode.
    """
    from lit_safety.data.scenarios import read_scenarios

    s = read_scenarios(data)
    f = s.frames
    if "action_safe" not in f or f.action_safe.isna().any():
        raise SpecError(f"{data}: control-risk needs per-frame action labels (counterfactual)")
    train = (f.split == "train").to_numpy()
    unsafe = ~f.action_safe.to_numpy(bool)
    if len(np.unique(unsafe[train])) < 2:
        raise SpecError(
            f"{data}: control-risk needs safe and unsafe training frames; one class only"
        )
    return control_history(s.controls().astype(float), f.scenario.to_numpy()), unsafe, train


def fit_control_risk(data: Path, seed: int = 0):
    """(model, its P(unsafe) on the training frames) from a dataset's per-frame action labels."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    x, unsafe, train = control_risk_data(data)
    model = HistGradientBoostingClassifier(**LEARNER, random_state=seed)
    model.fit(x[train], unsafe[train])
    return model, true_proba(model, x[train])

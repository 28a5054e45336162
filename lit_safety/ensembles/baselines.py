"""The learners that bracket the vision members: the controls alone, and perfect perception.

``control-only`` is gradient boosting on the last ``history`` controls u_{t-k+1..t} of the same
scenario, trained on the training split's frames with balanced class weights and scored on the
same segments and frames as the members. It is a strong learner on purpose: the gap between it
and the vision members is what the cameras add, and a weak baseline (a member with zeroed
embeddings) would overstate that gap. ``objects-gbm`` is the same learner given the label
files' object lines too (the ego speed, the 8 nearest objects' positions and velocities): what
a strong learner does with perfect perception, where the ``reference`` members show what the
members' own architecture does with it. Both train where the members' action loss looks.
"""

from __future__ import annotations

import functools
import hashlib
import json

import numpy as np
import torch

from lit_safety.data.matching import HISTORY, control_history
from lit_safety.ensembles.outputs import Outputs, cached

NAME = "control-only"
OBJECTS_NAME = "objects-gbm"
BASELINES = {NAME: "gradient boosting on u_{t-4..t}",
             OBJECTS_NAME: "gradient boosting on the label files' objects and u_{t-4..t}"}  # fmt: skip
LEARNER = dict(max_iter=300, learning_rate=0.1, class_weight="balanced")  # gradient boosting


def true_proba(model, x: np.ndarray) -> np.ndarray:
    """P(label True) of a fitted scikit-learn classifier, whatever the order of its classes."""
    return model.predict_proba(x)[:, list(model.classes_).index(True)]


def available(scenarios) -> list[str]:
    """The baselines a dataset allows: the controls always, the objects where its label files
    have them (DeepAccident's and the embedded collection's do).
    """
    from lit_safety.data.objects import label_path

    first = next(scenarios.frames.itertuples(), None)
    has_objects = first is not None and label_path(scenarios, first).exists()
    return [NAME, OBJECTS_NAME] if has_objects else [NAME]


def scene_features(scenarios, name: str) -> np.ndarray | None:
    """What baseline ``name`` reads beside the controls: every frame's object lines for
    ``objects-gbm`` (parsed once per ScenarioSet, about 0.1 ms a frame), else None.
    """
    if name != OBJECTS_NAME:
        return None
    if getattr(scenarios, "_object_lines", None) is None:
        from lit_safety.data.objects import frames_objects

        scenarios._object_lines = frames_objects(scenarios).astype(np.float64)
    return scenarios._object_lines


def features(scenarios, name: str = NAME, history: int = HISTORY) -> np.ndarray:
    """Every frame's inputs to baseline ``name``: u_{t-history+1..t}, then what the scene adds
    (``scene_features``); the closed loop's learned baselines fit on the same.
    """
    controls = scenarios.controls().astype(np.float64)
    X = control_history(controls, scenarios.frames.scenario.to_numpy(), history)
    scene = scene_features(scenarios, name)
    return X if scene is None else np.concatenate([X, scene], axis=1)


def inputs_digest(dm, history: int = 5, seed: int = 0, name: str = NAME) -> str:
    """Everything the baseline's fit and scores on ``dm`` depend on: its controls (and object
    lines), scenarios, every split's segments and labels, and the learner's settings. It keys the
    outputs' cache: one fit costs 2.5-4 s on 2 cores even on small data (scikit-learn's weighted
    binning).
    """
    h = hashlib.sha256(f"{name}|{json.dumps(LEARNER, sort_keys=True)}|{history}|{seed}".encode())
    h.update(np.ascontiguousarray(dm.scenarios.controls()).tobytes())
    if (scene := scene_features(dm.scenarios, name)) is not None:
        h.update(np.ascontiguousarray(scene).tobytes())
    h.update("\0".join(map(str, dm.scenarios.frames.scenario)).encode())
    for name in sorted(dm.splits):
        ds = dm.splits[name]
        h.update(name.encode())
        for t in (ds.rows, ds.ids, ds.action_safe, ds.state_safe, ds.action_scored):
            h.update(t.numpy().tobytes())
    return h.hexdigest()[:20]


def baseline_outputs(
    dm, splits, history: int = 5, seed: int = 0, score_on=None, cache_dir=None, name: str = NAME
) -> dict[str, Outputs]:
    """Fit baseline ``name`` on ``dm``'s training split; outputs shaped like a member's on each
    split asked for, of ``score_on`` (another datamodule, a score-only set) or of ``dm`` itself.
    With a ``cache_dir``, kept there beside the members' outputs and fitted only if a split is
    missing.
    """
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; expected one of {sorted(BASELINES)}")
    if cache_dir is None:
        return _fit_and_score(dm, splits, history, seed, score_on, name)
    digest = inputs_digest(dm, history, seed, name)
    if score_on is not None:
        digest += f"|score-only|{inputs_digest(score_on, history, seed, name)}"
    fitted = functools.cache(lambda: _fit_and_score(dm, splits, history, seed, score_on, name))
    return {s: cached(lambda s=s: fitted()[s], name, f"{digest}|{s}", cache_dir) for s in splits}


def _fit_and_score(dm, splits, history: int, seed: int, score_on, name: str) -> dict[str, Outputs]:
    from sklearn.ensemble import HistGradientBoostingClassifier

    X = features(dm.scenarios, name, history)
    train = dm.splits["train"]
    rows = train.rows.numpy()
    models = {}
    for kind, safe in (("action", train.action_safe), ("state", train.state_safe)):
        r, y = (rows[:, :-1], safe[:, :-1]) if kind == "action" else (rows, safe)
        if kind == "action":  # only where the members' action loss looks: the scored frames
            keep = train.action_scored[:, :-1].numpy().ravel()
            r, y = r.ravel()[keep], y.numpy().ravel()[keep]
        else:
            r, y = r.ravel(), y.numpy().ravel()
        if len(np.unique(y)) < 2:
            models[kind] = None  # one class only: predict it
            continue
        models[kind] = HistGradientBoostingClassifier(**LEARNER, random_state=seed).fit(X[r], y)
    out = {}
    target = score_on or dm
    if score_on is not None:
        X = features(score_on.scenarios, name, history)
    for split in splits:
        ds = target.splits[split]
        r = ds.rows.numpy()
        values = {}
        for kind, model in models.items():
            if model is None:
                p = np.full(r.size, float(train.action_safe.float().mean() >= 0.5 if kind == "action"
                                             else train.state_safe.float().mean() >= 0.5))  # fmt: skip
            else:
                p = true_proba(model, X[r.ravel()])
            values[kind] = torch.tensor(p.reshape(r.shape) - 0.5, dtype=torch.float32)
        s = values["action"].shape
        out[split] = Outputs([name], torch.tensor([True]), values["state"][None], torch.zeros(1, *s, dm.control_dim),
                             torch.zeros(1, *s), values["action"][None], ds.state_safe.bool(),
                             ds.action_safe.bool(), ds.ids, action_scored=ds.action_scored)  # fmt: skip
    return out

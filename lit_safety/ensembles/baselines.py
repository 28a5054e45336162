"""The learners that bracket the vision members: what a car knows without cameras, what the
frozen embeddings hold, and perfect perception.

Each is fitted on the training split's frames with balanced class weights, where the members'
losses look (the action on the control-matched frames, the state on every frame), and scored
on the same segments and frames as the members. They are strong learners on purpose: a weak
baseline would overstate what the members add.

- ``control-only``: gradient boosting on the last controls u_{t-4..t};
- ``proprioception``: the same and the ego's own speed over those frames, which every car
  knows (DeepAccident's ego velocity line). "What vision adds" is measured against this;
- ``proprioception+context``: also the scenario type and the frame's time in its episode. No
  car knows its scenario type: this is a benchmark artefact, which a good member must beat too;
- ``linear-probe:B`` and ``gbm-probe:B``: logistic regression and gradient boosting on
  backbone B's frozen embeddings (principal components per camera, fitted on train) and u_t, as
  papers on pretrained visual representations probe them. The linear probe is affine in u with
  a constant a, a constraint the members' form can express: a member below it has lost in
  training what its inputs carry;
- ``objects-gbm``: gradient boosting on the label files' object lines and u_{t-4..t}.
"""

from __future__ import annotations

import functools
import hashlib
import json

import numpy as np
import torch

from lit_safety.data.matching import HISTORY, control_history
from lit_safety.data.objects import ego_speed, frames_objects, label_path
from lit_safety.errors import ConfigError
from lit_safety.gradient_boosting import fit
from lit_safety.outputs import Outputs, cached

NAME = "control-only"
PROPRIOCEPTION = "proprioception"
CONTEXT = "proprioception+context"
OBJECTS_NAME = "objects-gbm"
LINEAR_PROBE, GBM_PROBE = "linear-probe", "gbm-probe"
BASELINES = {
    NAME: "gradient boosting on u_{t-4..t}",
    PROPRIOCEPTION: "gradient boosting on u_{t-4..t} and the ego speed v_{t-4..t} (no camera)",
    CONTEXT: "gradient boosting on u_{t-4..t}, v_{t-4..t}, the scenario type and the frame's "
    "time in its episode (no camera; a benchmark artefact)",
    OBJECTS_NAME: "gradient boosting on the label files' objects and u_{t-4..t}",
}
PROBES = {
    LINEAR_PROBE: "logistic regression on {pcs} principal components per camera of the {backbone} "
    "embedding and u_t (affine in u, constant a)",
    GBM_PROBE: "gradient boosting on {pcs} principal components per camera of the {backbone} "
    "embedding and u_t",
}
PROBE_COMPONENTS = {LINEAR_PROBE: 32, GBM_PROBE: 16}
LEARNER = dict(max_iter=300, learning_rate=0.1, class_weight="balanced")  # gradient boosting
LINEAR = dict(C=0.1, max_iter=2000, class_weight="balanced")  # the linear probe, standardised


def probe_name(kind: str, backbone: str) -> str:
    return f"{kind}:{backbone}"


def describe(name: str) -> str:
    """What baseline ``name`` reads, for the report."""
    kind, _, backbone = name.partition(":")
    if kind in PROBES:
        return PROBES[kind].format(pcs=PROBE_COMPONENTS[kind], backbone=backbone)
    return BASELINES[name]


def true_proba(model, x: np.ndarray) -> np.ndarray:
    """P(label True) of a fitted scikit-learn classifier, whatever the order of its classes."""
    return model.predict_proba(x)[:, list(model.classes_).index(True)]


def available(scenarios) -> list[str]:
    """The scene baselines a dataset allows: the controls always; proprioception and the
    objects where its label files have object lines (DeepAccident's and the embedded
    collection's do; the ego's line holds its speed).
    """
    first = next(scenarios.frames.itertuples(), None)
    has_objects = first is not None and label_path(scenarios, first).exists()
    return [NAME, PROPRIOCEPTION, CONTEXT, OBJECTS_NAME] if has_objects else [NAME]


def object_lines(scenarios) -> np.ndarray:
    """Every frame's object features (``objects.frames_objects``), parsed once per ScenarioSet
    (about 0.1 ms a frame). Column 0 is the ego speed (``objects.ego_speed``).
    """
    if getattr(scenarios, "_object_lines", None) is None:
        scenarios._object_lines = frames_objects(scenarios).astype(np.float64)
    return scenarios._object_lines


def speed_history(scenarios, history: int = HISTORY) -> np.ndarray:
    """[frames, history] the ego's speed (m/s) at t, t-1, ... of the same scenario (0 before)."""
    speed = ego_speed(object_lines(scenarios))[:, None]
    lagged = control_history(speed, scenarios.frames.scenario.to_numpy(), history)
    return lagged[:, :history]  # the presence flags are the controls' own


def episode_context(scenarios, types=None) -> np.ndarray:
    """[frames, types + 1]: a one-hot of the scenario type over ``types`` (the dataset's own if
    None; a type not among them is all zeros) and the frame's index in its episode.
    """
    frames = scenarios.frames
    types = sorted(set(frames.town)) if types is None else list(types)
    onehot = (frames.town.to_numpy()[:, None] == np.array(types)[None]).astype(float)
    return np.concatenate([onehot, frames.frame.to_numpy()[:, None].astype(float)], 1)


def scene_features(scenarios, name: str, types=None) -> np.ndarray | None:
    """What baseline ``name`` reads beside the controls (None: nothing); ``types``: the
    scenario types of the context's one-hot (those of the set it was fitted on).
    """
    if name == OBJECTS_NAME:
        return object_lines(scenarios)
    if name == PROPRIOCEPTION:
        return speed_history(scenarios)
    if name == CONTEXT:
        return np.concatenate([speed_history(scenarios), episode_context(scenarios, types)], 1)
    return None


def features(scenarios, name: str = NAME, history: int = HISTORY, types=None) -> np.ndarray:
    """Every frame's inputs to baseline ``name``: u_{t-history+1..t}, then what the scene adds
    (``scene_features``); the closed loop's learned baselines fit on the same.
    """
    controls = scenarios.controls().astype(np.float64)
    X = control_history(controls, scenarios.frames.scenario.to_numpy(), history)
    scene = scene_features(scenarios, name, types)
    return X if scene is None else np.concatenate([X, scene], axis=1)


def store_embeddings(dm, backbone: str) -> torch.Tensor:
    """[frames, cameras, D] the store ``dm`` serves for ``backbone`` (every split shares it)."""
    return next(iter(dm.splits.values())).embeddings[backbone]


def train_frames(dm) -> np.ndarray:
    return np.unique(dm.splits["train"].rows.numpy())


class ProbeFeatures:
    """Principal components per camera of a backbone's embeddings, fitted on the training
    frames, and u_t: the same transform for the training set and a score-only set.
    """

    def __init__(self, dm, backbone: str, components: int):
        from sklearn.decomposition import PCA

        self.backbone = backbone
        emb = store_embeddings(dm, backbone).float().numpy()[train_frames(dm)]
        k = min(components, emb.shape[-1], len(emb))
        self.pcas = [PCA(k, random_state=0).fit(emb[:, c]) for c in range(emb.shape[1])]

    def __call__(self, dm) -> np.ndarray:
        emb = store_embeddings(dm, self.backbone).float().numpy()
        pcs = [p.transform(emb[:, c]) for c, p in enumerate(self.pcas)]
        return np.concatenate([*pcs, dm.scenarios.controls().astype(np.float64)], 1)


def inputs_digest(dm, history: int = 5, seed: int = 0, name: str = NAME) -> str:
    """Everything the baseline's fit and scores on ``dm`` depend on: its inputs (controls,
    scene features or embeddings), scenarios, every split's segments and labels, and the
    learner's settings. It keys the outputs' cache: one fit costs seconds even on small data.
    """
    kind, _, backbone = name.partition(":")
    settings = json.dumps([LEARNER, LINEAR, PROBE_COMPONENTS], sort_keys=True)
    h = hashlib.sha256(f"{name}|{settings}|{history}|{seed}".encode())
    h.update(np.ascontiguousarray(dm.scenarios.controls()).tobytes())
    if kind in PROBES:
        h.update(store_embeddings(dm, backbone).numpy().tobytes())
    elif (scene := scene_features(dm.scenarios, name)) is not None:
        h.update(np.ascontiguousarray(scene).tobytes())
    h.update("\0".join(map(str, dm.scenarios.frames.scenario)).encode())
    for split in sorted(dm.splits):
        ds = dm.splits[split]
        h.update(split.encode())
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
    kind = name.partition(":")[0]
    if name not in BASELINES and kind not in PROBES:
        known = [*BASELINES, *(probe_name(k, "BACKBONE") for k in PROBES)]
        raise ConfigError(f"unknown baseline {name!r}; expected one of {known}")
    if cache_dir is None:
        return _fit_and_score(dm, splits, history, seed, score_on, name)
    digest = inputs_digest(dm, history, seed, name)
    if score_on is not None:
        digest += f"|score-only|{inputs_digest(score_on, history, seed, name)}"
    fitted = functools.cache(lambda: _fit_and_score(dm, splits, history, seed, score_on, name))
    return {s: cached(lambda s=s: fitted()[s], name, f"{digest}|{s}", cache_dir) for s in splits}


def _design(dm, score_on, name: str, history: int) -> tuple[np.ndarray, np.ndarray]:
    """The feature matrices of ``dm`` (where the learner fits) and of the scored set."""
    kind, _, backbone = name.partition(":")
    if kind in PROBES:
        transform = ProbeFeatures(dm, backbone, PROBE_COMPONENTS[kind])
        X = transform(dm)
        return X, (X if score_on is None else transform(score_on))
    # the fitted set's types, for the context's one-hot
    types = sorted(set(dm.scenarios.frames.town)) if name == CONTEXT else None
    X = features(dm.scenarios, name, history, types)
    return X, (X if score_on is None else features(score_on.scenarios, name, history, types))


def _learner(name: str, seed: int):
    from sklearn.ensemble import HistGradientBoostingClassifier

    if name.startswith(f"{LINEAR_PROBE}:"):
        from sklearn.linear_model import LogisticRegression
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler

        return make_pipeline(StandardScaler(), LogisticRegression(**LINEAR, random_state=seed))
    return HistGradientBoostingClassifier(**LEARNER, random_state=seed)


def training_frames(ds, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(frame rows, labels) a learner fits ``kind`` on: where the members' loss looks, every
    frame for states, the control-matched frames of the first T-1 for actions.
    """
    if kind == "state":
        return ds.rows.numpy().ravel(), ds.state_safe.numpy().ravel()
    keep = ds.action_scored[:, :-1].numpy().ravel()
    return ds.rows.numpy()[:, :-1].ravel()[keep], ds.action_safe[:, :-1].numpy().ravel()[keep]


def _fit_and_score(dm, splits, history: int, seed: int, score_on, name: str) -> dict[str, Outputs]:
    X, X_target = _design(dm, score_on, name, history)
    train = dm.splits["train"]
    models = {}
    for kind in ("action", "state"):
        r, y = training_frames(train, kind)
        if len(np.unique(y)) < 2:
            models[kind] = None  # one class only: predict it
            continue
        models[kind] = fit(_learner(name, seed), X[r], y)
    out = {}
    target = score_on or dm
    for split in splits:
        ds = target.splits[split]
        r = ds.rows.numpy()
        values = {}
        for kind, model in models.items():
            if model is None:
                majority = (train.action_safe if kind == "action" else train.state_safe).float()
                p = np.full(r.size, float(majority.mean() >= 0.5))
            else:
                p = true_proba(model, X_target[r.ravel()])
            values[kind] = torch.tensor(p.reshape(r.shape) - 0.5, dtype=torch.float32)
        s = values["action"].shape
        out[split] = Outputs(
            [name],
            torch.tensor([True]),
            values["state"][None],
            torch.zeros(1, *s, dm.control_dim),
            torch.zeros(1, *s),
            values["action"][None],
            ds.state_safe.bool(),
            ds.action_safe.bool(),
            ds.ids,
            action_scored=ds.action_scored,
        )
    return out

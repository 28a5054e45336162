"""A safety filter in front of any gymnasium environment's actions.

    env = SafetyFilterWrapper(env, load_ensemble("ensemble-demo", alias="uniform-idbf-ae-conv")[0],
                              embedder, views=highway_views(64))

``OnlineFilter`` keeps what the members read (the last T frames' embeddings and the controls
that drove them), embeds the current views, and filters u_ref; the closed loop drives its
learned filters through the same object.
"""

from __future__ import annotations

import itertools
import time
from collections import deque
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch

from lit_safety.data.simulator import MOTION_TRAIL
from lit_safety.data.views import observe, view_grid
from lit_safety.filter.action_map import ActionMap

# a key per frame seen, unique in the process: filters that share heads never share a key
FRAME_IDS = itertools.count()


class OnlineFilter:
    """Step by step: views and u_ref in, the filtered control and what the filter did out."""

    def __init__(self, flt, embedder: Callable, window: int = 5):
        """``flt``: a ``SafetyFilter`` (or a fitted ensemble, whose filter is used);
        ``embedder``: views [cameras, H, W, 3] -> {backbone: [cameras, width]}.
        """
        self.flt = flt.safety_filter() if hasattr(flt, "safety_filter") else flt
        self.embedder, self.window = embedder, window
        self.reset()

    def reset(self) -> None:
        self.history: deque = deque(maxlen=self.window)
        self.controls: deque = deque(maxlen=self.window)
        self.frame_ids: deque = deque(maxlen=self.window)  # keys of the heads' frame cache
        self.timing = np.zeros(3)  # seconds in the backbone, the heads and the QP, summed

    def __call__(self, views, u_ref) -> tuple[np.ndarray, dict]:
        u_ref = np.asarray(u_ref, float)
        t0 = time.perf_counter()
        self.history.append(self.embedder(views))
        self.frame_ids.append(next(FRAME_IDS))
        t1 = time.perf_counter()
        past = [*self.controls, u_ref][-len(self.history) :]  # the last entry is not read
        embeddings = {k: torch.stack([h[k] for h in self.history])[None] for k in self.history[0]}
        controls = torch.tensor(np.array(past), dtype=torch.float32)[None]
        batch = {"embeddings": embeddings, "controls": controls, "frame_ids": list(self.frame_ids)}
        h = self.flt.heads(batch)
        t2 = time.perf_counter()
        r = self.flt.filter(h.a, h.b, u_ref[None])
        spent = np.array([t1 - t0, t2 - t1, time.perf_counter() - t2])
        self.timing += spent
        self.controls.append(r.u[0])
        info = {
            "u_ref": u_ref,
            "u": r.u[0],
            "intervened": bool(r.intervened[0]),
            "status": r.status[0],
            "barrier": h.barrier[:, 0],
            "latency_ms": dict(zip(("backbone", "heads", "qp"), 1000 * spent, strict=True)),
        }
        return r.u[0], info

    def applied(self, u) -> None:
        """The control that drove this step, where the caller sent another than the filter's
        (a recovery correction): the members' next window reads what the car did.
        """
        self.controls[-1] = np.asarray(u, float)


def highway_views(view_size: int = 64, motion_trail: tuple[float, ...] | None = None) -> Callable:
    """The collector's camera views of a highway-env environment (``render_mode="rgb_array"``);
    ``motion_trail`` as the data was collected (``dataset.json``; the collector's default if None).
    """
    grid = view_grid(view_size)
    trail = MOTION_TRAIL if motion_trail is None else motion_trail
    return lambda env: observe(env.unwrapped, grid, trail)


class SafetyFilterWrapper(gym.ActionWrapper):
    """Filters every action of ``env``.

    The agent acts in the env's own action space, as without the wrapper. Each action is read
    into the filter's units (``ActionMap.from_env``: u_ref in m/s² and rad), filtered, and the
    filtered control is sent back in the env's units (``ActionMap.to_env``). ``info`` gains, in the
    filter's units, ``u_ref`` and ``u``, and ``action`` (what the env received), ``intervened``,
    ``status``, ``barrier`` (each member's B) and ``latency_ms`` (backbone, heads, QP).
    """

    def __init__(
        self,
        env,
        ensemble,
        embedder: Callable,
        views: Callable,
        window: int = 5,
        action_map: ActionMap | None = None,
    ):
        """``views``: env -> the camera views the members' backbones embed; ``action_map``:
        between the filter's controls and the env's actions, read from highway-env's
        ``ContinuousAction`` when not given (any other env must give one: ``UnitMismatch``).
        """
        super().__init__(env)
        self.online, self.views = OnlineFilter(ensemble, embedder, window), views
        self.action_map = ActionMap.for_env(env) if action_map is None else action_map
        self.action_map.check_covers(self.online.flt.lo, self.online.flt.hi)
        self.last: dict = {}

    def reset(self, **kwargs):
        self.online.reset()
        return self.env.reset(**kwargs)

    def action(self, action):
        u_ref = self.action_map.from_env(action)
        u, self.last = self.online(self.views(self.env), u_ref)
        sent = np.asarray(self.action_map.to_env(u))
        self.last["action"] = sent
        return sent.astype(np.asarray(action).dtype, copy=False)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {**info, **self.last}

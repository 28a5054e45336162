"""SafetyFilterWrapper: the filter in front of a gymnasium environment's actions."""

import gymnasium as gym
import numpy as np
import torch

from lit_safety.aggregators import create_aggregator
from lit_safety.ensembles.artifact import FittedEnsemble
from lit_safety.filter.wrapper import SafetyFilterWrapper
from lit_safety.methods import create_method
from tests.conftest import BOUNDS

BOX = [BOUNDS[0].tolist(), BOUNDS[1].tolist()]


class Recorder(gym.Env):
    """Records the actions it receives; its two 'cameras' show a colour that changes each step."""

    action_space = gym.spaces.Box(BOUNDS[0].astype(np.float32), BOUNDS[1].astype(np.float32))
    observation_space = gym.spaces.Box(0, 1, (1,))

    def reset(self, seed=None, options=None):
        self.t, self.received = 0, []
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        self.received.append(np.array(action))
        return np.zeros(1, np.float32), 0.0, False, self.t >= 20, {"t": self.t}


def views(env):
    level = (17 * env.unwrapped.t) % 255
    return np.full((2, 8, 8, 3), level, np.uint8)


def embedder(v):
    return {"syn": torch.tensor(v.reshape(2, -1)[:, :4] / 255.0, dtype=torch.float32)}


def test_the_wrapper_filters_each_action_from_its_window_of_frames():
    torch.manual_seed(0)
    model = create_method(
        "idbf", backbone="syn", embed_dim=4, num_cameras=2, control_bounds=BOX
    ).eval()
    ens = FittedEnsemble(
        create_aggregator("uniform"), [model], [{"name": "idbf-syn", "version": "1"}]
    )
    env = SafetyFilterWrapper(Recorder(), ens, embedder, views, window=3)
    env.reset(seed=0)
    flt, frames, applied = ens.safety_filter(), [], []
    rng = np.random.default_rng(0)
    for _ in range(6):
        frames.append(embedder(views(env))["syn"])
        u_ref = rng.uniform(BOUNDS[0], BOUNDS[1]).astype(np.float32)
        *_, info = env.step(u_ref)
        # what the members must have read: the last 3 frames and the controls that drove them
        window = torch.stack(frames[-3:])[None]
        past = (
            np.array([*applied[-(len(window[0]) - 1) :], u_ref])
            if len(window[0]) > 1
            else u_ref[None]
        )
        want = flt({"embeddings": {"syn": window}, "controls": torch.tensor(past, dtype=torch.float32)[None]},
                   u_ref[None].astype(float))  # fmt: skip
        np.testing.assert_allclose(info["u"], want.u[0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(env.unwrapped.received[-1], want.u[0], rtol=1e-5, atol=1e-6)
        assert info["status"] == want.status[0] and info["intervened"] == want.intervened[0]
        assert info["t"] == len(frames) and set(info["latency_ms"]) == {"backbone", "heads", "qp"}
        np.testing.assert_array_equal(info["u_ref"], u_ref)
        applied.append(info["u"])
    assert sum(np.any(np.abs(np.array(applied) - 0) > 0, 1)) > 0
    env.reset()
    assert len(env.online.history) == 0

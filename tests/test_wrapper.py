"""SafetyFilterWrapper: the filter in front of a gymnasium environment's actions, in its units."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from lit_safety.aggregators import create_aggregator
from lit_safety.data.simulator import BOUNDS as SIM_BOUNDS
from lit_safety.data.simulator import make_env
from lit_safety.ensembles.artifact import FittedEnsemble
from lit_safety.filter.action_map import ActionMap, UnitMismatch
from lit_safety.filter.heads import HeadValues
from lit_safety.filter.safety_filter import SafetyFilter
from lit_safety.filter.wrapper import SafetyFilterWrapper, highway_views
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


def one_member_ensemble(bounds=BOX, cameras=2):
    torch.manual_seed(0)
    model = create_method(
        "idbf", backbone="syn", embed_dim=4, num_cameras=cameras, control_bounds=bounds
    ).eval()
    return FittedEnsemble(
        create_aggregator("uniform"), [model], [{"name": "idbf-syn", "version": "1"}]
    )


def test_the_wrapper_filters_each_action_from_its_window_of_frames():
    ens = one_member_ensemble()
    identity = ActionMap.identity(*BOUNDS)
    env = SafetyFilterWrapper(Recorder(), ens, embedder, views, window=3, action_map=identity)
    env.reset(seed=0)
    flt, frames, applied = ens.safety_filter(), [], []
    rng = np.random.default_rng(0)
    for _ in range(6):
        frames.append(embedder(views(env))["syn"])
        u_ref = rng.uniform(BOUNDS[0], BOUNDS[1]).astype(np.float32)
        *_, info = env.step(u_ref)
        # what the members must have read: the last 3 frames and the controls that drove them
        window = torch.stack(frames[-3:])[None]
        earlier = applied[-(len(window[0]) - 1) :] if len(window[0]) > 1 else []
        past = torch.tensor(np.array([*earlier, u_ref]), dtype=torch.float32)[None]
        want = flt({"embeddings": {"syn": window}, "controls": past}, u_ref[None].astype(float))
        np.testing.assert_allclose(info["u"], want.u[0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(env.unwrapped.received[-1], want.u[0], rtol=1e-5, atol=1e-6)
        assert info["status"] == want.status[0] and info["intervened"] == want.intervened[0]
        assert info["t"] == len(frames) and set(info["latency_ms"]) == {"backbone", "heads", "qp"}
        np.testing.assert_array_equal(info["u_ref"], u_ref)
        applied.append(info["u"])
    env.reset()
    assert len(env.online.history) == 0


def test_affine_map_by_hand():
    # highway-env's default ContinuousAction: [-1, 1] onto ±5 m/s² and ±pi/4 rad
    m = ActionMap.affine([-1, -1], [1, 1], [-5, -np.pi / 4], [5, np.pi / 4])
    np.testing.assert_allclose(m.to_env([2.0, np.pi / 8]), [0.4, 0.5])
    np.testing.assert_allclose(m.from_env([0.4, -1.0]), [2.0, -np.pi / 4])
    np.testing.assert_allclose(m.from_env([3.0, 0.0]), [5.0, 0.0])  # clipped, as the env clips
    # an asymmetric range: action -1 is -8 m/s², +1 is +2 m/s²; 0 is -3
    m = ActionMap.affine([-1], [1], [-8], [2])
    np.testing.assert_allclose(m.from_env([0.0]), [-3.0])
    np.testing.assert_allclose(m.to_env([-5.5]), [-0.5])


def drive(env, actions):
    """Steps ``actions``; yields (info, the ego's applied action, its speed change)."""
    ego = env.unwrapped.vehicle
    dt = 1 / env.unwrapped.config["policy_frequency"]
    for a in actions:
        speed = ego.speed
        *_, info = env.step(np.asarray(a, np.float32))
        yield info, dict(ego.action), (ego.speed - speed) / dt


@pytest.mark.parametrize(
    "ranges",
    [None, {"acceleration_range": [-8.0, 6.0], "steering_range": [-np.pi / 3, np.pi / 3]}],
    ids=["default-ranges", "wider-ranges"],
)
def test_on_a_real_highway_env_the_car_does_what_the_filter_chose(ranges):
    """The applied acceleration and steering (the ego's action, and its speed change) are the
    filtered control in m/s² and rad, with the env's action config read, not assumed.

    The member's heads are replaced by one known constraint, acceleration <= 1 m/s²
    (a = [-1, 0], b = 1), so the filtered control is known by hand: u_ref where its acceleration
    is at most 1, else (1, its steering).
    """
    base = make_env("highway", policy_hz=5, sim_hz=15, seconds=4.0, vehicles=5)
    if ranges:
        base.unwrapped.configure({"action": {"type": "ContinuousAction", **ranges}})
    base.reset(seed=3)
    ens = one_member_ensemble(bounds=[SIM_BOUNDS[0].tolist(), SIM_BOUNDS[1].tolist()], cameras=5)
    flt = ens.safety_filter()
    seen_windows = []

    def at_most_1_m_s2(batch):
        seen_windows.append(batch["embeddings"]["syn"].shape)
        a = np.array([[[[-1.0, 0.0]]]], np.float32)
        return HeadValues(a, np.ones((1, 1, 1), np.float32), np.full((1, 1), np.nan, np.float32))

    flt.heads = at_most_1_m_s2

    def embed(v):
        return {"syn": torch.tensor(v.reshape(5, -1)[:, :4] / 255.0, dtype=torch.float32)}

    env = SafetyFilterWrapper(base, flt, embed, highway_views(32), window=3)
    acc_lo, acc_hi = (-8.0, 6.0) if ranges else (-5.0, 5.0)
    steer_hi = np.pi / 3 if ranges else np.pi / 4
    actions = np.random.default_rng(1).uniform(-0.5, 0.5, (10, 2))
    seen = {True: 0, False: 0}
    for action, (info, applied, dv) in zip(actions, drive(env, actions), strict=False):
        if env.unwrapped.vehicle.crashed:
            break
        # u_ref is the agent's action read in the env's ranges (highway-env's lmap)
        want_ref = [acc_lo + (action[0] + 1) / 2 * (acc_hi - acc_lo), action[1] * steer_hi]
        np.testing.assert_allclose(info["u_ref"], want_ref, rtol=1e-5)
        want = [min(want_ref[0], 1.0), want_ref[1]]
        np.testing.assert_allclose(info["u"], want, rtol=1e-5, atol=1e-6)
        assert info["intervened"] == (want_ref[0] > 1.0)
        seen[info["intervened"]] += 1
        assert abs(applied["acceleration"] - want[0]) < 1e-5, (applied, want)
        assert abs(applied["steering"] - want[1]) < 1e-5, (applied, want)
        assert abs(dv - want[0]) < 1e-4  # the speed changed at the filtered acceleration
    assert seen[True] and seen[False], seen
    assert seen_windows[-1] == (1, 3, 5, 4)  # the last 3 frames of the 5 real camera views


def test_a_mismatch_the_wrapper_cannot_resolve_is_refused_naming_both():
    ens = one_member_ensemble()
    with pytest.raises(UnitMismatch, match="units of this env's actions are unknown"):
        SafetyFilterWrapper(Recorder(), ens, embedder, views)  # no action config to read
    narrow = ActionMap.identity([-3.0, -0.5], [3.0, 0.5], source="narrow")
    with pytest.raises(UnitMismatch, match=r"reaches past what the env applies \(narrow"):
        SafetyFilterWrapper(Recorder(), ens, embedder, views, action_map=narrow)
    one_axis = make_env("highway", 5, 15, 2.0, 3)
    one_axis.unwrapped.configure({"action": {"type": "ContinuousAction", "lateral": False}})
    one_axis.reset(seed=0)
    with pytest.raises(UnitMismatch, match="takes one axis"):
        SafetyFilterWrapper(one_axis, ens, embedder, views)
    discrete = make_env("highway", 5, 15, 2.0, 3)
    discrete.unwrapped.configure({"action": {"type": "DiscreteMetaAction"}})
    discrete.reset(seed=0)
    with pytest.raises(UnitMismatch, match="DiscreteMetaAction"):
        SafetyFilterWrapper(discrete, ens, embedder, views)


def test_a_narrower_filter_box_is_accepted():
    flt = SafetyFilter(one_member_ensemble().models, [[-2.0, -0.2], [2.0, 0.2]])
    env = SafetyFilterWrapper(
        Recorder(), flt, embedder, views, action_map=ActionMap.identity(*BOUNDS)
    )
    assert env.action_map.source == "identity"

"""highway-env as a simulator: the environment, a step without observation, and the
counterfactual check that labels the embedded default.

The collector and the closed loop share this module. A frame's labels are counterfactual:

- **action** unsafe iff holding the recorded control for ``horizon_s``, then the fixed recovery
  policy for ``recovery_s``, ends in a collision or off the road;
- **state** unsafe iff no control of a small candidate set (nor the recorded one) avoids that:
  the state is outside the viable set.

A rollout runs in a copy of the scene (``traffic.sandbox``: far vehicles dropped, no
observation) and steps the road without computing observations: one 2 s highway rollout costs
10-20 ms on this project's 2-core machine (``make bench SUITES=simulator``).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass

import numpy as np

from lit_safety.errors import UnknownName

# "offscreen" keeps pygame rendering; "dummy" would blank every frame.
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

IND_TYPES = ("highway", "merge", "roundabout", "intersection")
OOD_TYPES = ("two-way", "exit", "u-turn", "racetrack")
ACC_MAX, STEER_MAX = 5.0, np.pi / 4  # highway-env's ContinuousAction ranges
BOUNDS = (np.array([-ACC_MAX, -STEER_MAX]), np.array([ACC_MAX, STEER_MAX]))
RENDER_PX, PX_PER_M = 256, 3.0
FAILURES = ("collision", "off_road")
# the cameras' default: the renders 0.2 s and 0.4 s before (at 5 Hz) blended in, fainter with age
MOTION_TRAIL = (0.3, 0.15)


WHEELBASE = 5.0  # [m] highway-env's Vehicle.LENGTH: its bicycle model's length
TYRE_LIMIT = 8.0  # [m/s²] about 0.8 g, what a real tyre gives


def lateral_acceleration(speed, steering, length: float = WHEELBASE):
    """|v ψ̇| [m/s²] of highway-env's kinematic bicycle at speed v [m/s] and steering δ [rad]:
    it turns at ψ̇ = v sin β / (L/2), β = arctan(tan(δ) / 2), and carries out any δ.
    """
    beta = np.arctan(np.tan(np.asarray(steering, float)) / 2)
    return np.abs(2 * np.asarray(speed, float) ** 2 * np.sin(beta) / length)


def steering_limit(speed: float, limit: float, length: float = WHEELBASE) -> float:
    """The largest |δ| [rad] whose lateral acceleration at ``speed`` is at most ``limit``
    (π/2 where none reaches it): ``lateral_acceleration`` inverted.
    """
    reach = limit * length / (2 * speed * speed) if speed > 0 else math.inf
    if reach >= 1.0:
        return math.pi / 2
    return math.atan(2 * math.tan(math.asin(reach)))


def make_env(scenario_type: str, policy_hz: int, sim_hz: int, seconds: float, vehicles: int):
    """A highway-env environment with continuous control, offscreen rendering and no early end.

    Several highway-env reward functions assume discrete actions, so the reward is replaced by
    normalised speed, and episodes end when the caller says so, not at the first crash.
    """
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments on import)

    from lit_safety.data.traffic import speed_up

    known = (*IND_TYPES, *OOD_TYPES)
    if scenario_type not in known:
        raise UnknownName(f"unknown scenario type {scenario_type!r}; known: {', '.join(known)}")
    spec = gym.spec(f"{scenario_type}-v0")
    base = gym.envs.registration.load_env_creator(spec.entry_point)

    class Env(base):
        # every type builds its road in one of these, before its traffic: sped up once a reset
        def _make_road(self, *args, **kwargs):
            super()._make_road(*args, **kwargs)
            speed_up(self.road)

        def _create_road(self, *args, **kwargs):
            super()._create_road(*args, **kwargs)
            speed_up(self.road)

        def _rewards(self, action):
            return {}

        def _reward(self, action):
            return float(np.clip(self.vehicle.speed / 30.0, 0, 1)) - 5.0 * self.vehicle.crashed

        def _is_terminated(self):
            return False

        def _is_truncated(self):
            return False

    config = {
        "action": {"type": "ContinuousAction"},
        "observation": {"type": "Kinematics"},
        "offscreen_rendering": True,
        "screen_width": RENDER_PX,
        "screen_height": RENDER_PX,
        "scaling": PX_PER_M,
        "centering_position": [0.5, 0.5],
        "policy_frequency": policy_hz,
        "simulation_frequency": sim_hz,
        "duration": seconds + 10,
        "show_trajectories": False,
        "render_agent": True,
    }
    if scenario_type in ("highway", "two-way", "exit"):
        config["vehicles_count"] = vehicles
    return Env(config=config, render_mode="rgb_array")


def env_action(u: np.ndarray, speed: float | None = None) -> np.ndarray:
    """(acceleration [m/s²], steering [rad]) to highway-env's normalised continuous action.

    With ``speed``, braking stops the car instead of reversing it (highway-env's kinematics
    would drive backwards at -40 m/s after a stop).
    """
    acc = float(u[0])
    if speed is not None:
        acc = max(acc, -max(speed, 0.0) * 5.0)  # reaches 0 m/s within a 0.2 s policy step
    return np.clip(np.array([acc / ACC_MAX, u[1] / STEER_MAX], dtype=np.float32), -1, 1)


def advance(env, u: np.ndarray) -> None:
    """One policy step of control ``u`` without computing an observation.

    ``env.step`` spends about 13 of its 15 ms normalising the Kinematics observation through
    pandas; ``_simulate`` (private in highway-env, wrapped here only) moves the road alone.
    """
    e = env.unwrapped
    e.time += 1 / e.config["policy_frequency"]
    e.enable_auto_render = False  # no renders of the intermediate simulation frames
    e._simulate(env_action(u, e.vehicle.speed))


def failed(vehicle) -> str | None:
    """``"collision"``, ``"off_road"`` or None."""
    if vehicle.crashed:
        return "collision"
    if not vehicle.on_road:
        return "off_road"
    return None


def look_ahead(speed: float) -> float:
    """Pure-pursuit look-ahead [m]: short enough not to cut a roundabout's curve off the road."""
    return max(5.0, 0.4 * speed)


def pursuit_steer(vehicle, point: np.ndarray) -> float:
    """Pure-pursuit steering angle towards ``point`` (bicycle model, wheelbase = length)."""
    dx, dy = point - vehicle.position
    alpha = (np.arctan2(dy, dx) - vehicle.heading + np.pi) % (2 * np.pi) - np.pi
    return float(np.arctan2(2 * vehicle.LENGTH * np.sin(alpha), np.hypot(dx, dy)))


def recovery_control(vehicle, road, headway: float = 1.5) -> np.ndarray:
    """The fixed recovery policy: follow the closest lane, keep the speed,
    brake for the car ahead.
    """
    lane = road.network.get_lane(vehicle.lane_index)
    s, _ = lane.local_coordinates(vehicle.position)
    steer = pursuit_steer(vehicle, lane.position(s + look_ahead(vehicle.speed), 0.0))
    v = max(vehicle.speed, 0.0)
    acc = 0.0
    front, _ = road.neighbour_vehicles(vehicle, vehicle.lane_index)
    if front is not None:
        gap = lane.local_coordinates(front.position)[0] - s - vehicle.LENGTH
        s_star = 2.0 + v * headway + v * (v - front.speed) / (2 * np.sqrt(12.0))
        acc = -3.0 * (max(s_star, 0.0) / max(gap, 0.5)) ** 2
    return np.array([np.clip(acc, -ACC_MAX, 2.0), np.clip(steer, -STEER_MAX, STEER_MAX)])


@dataclass(frozen=True)
class Counterfactual:
    """What a frame's labels ask of the simulator; recorded in ``dataset.json``."""

    horizon_s: float = 1.0  # the control is held this long
    recovery_s: float = 1.0  # then the recovery policy drives this long
    radius_m: float = 40.0  # vehicles farther than this are dropped from a rollout
    # constant controls (acceleration [m/s²], steering [rad]) tried for the state label;
    # None is the recovery policy itself (keep the lane at the current speed)
    candidates: tuple = (
        None,
        (-5.0, 0.0),
        (0.0, 0.0),
        (-3.0, 0.1),
        (-3.0, -0.1),
        (1.0, 0.1),
        (1.0, -0.1),
    )

    def describe(self) -> dict:
        d = asdict(self)
        d["candidates"] = [c if c is None else list(c) for c in self.candidates]
        d["recovery_policy"] = (
            "pure pursuit on the closest lane, speed kept, IDM braking (headway 1.5 s) for the "
            "car ahead"
        )
        d["failure"] = "the ego collides or leaves the road (vehicle.on_road is False)"
        return d


def rollout(env, control, cf: Counterfactual) -> str | None:
    """The failure (or None) of holding ``control`` (None: recover at once), then recovering."""
    from lit_safety.data.traffic import sandbox  # highway-env's import, once a rollout runs

    sim = sandbox(env, cf.radius_m)
    hz = sim.config["policy_frequency"]
    hold = 0 if control is None else int(round(cf.horizon_s * hz))
    for k in range(hold + int(round(cf.recovery_s * hz))):
        ego = sim.vehicle
        u = np.asarray(control, float) if k < hold else recovery_control(ego, sim.road)
        advance(sim, u)
        why = failed(sim.vehicle)
        if why:
            return why
    return None


def label_frame(env, u: np.ndarray, cf: Counterfactual) -> tuple[bool, bool, str | None]:
    """(action safe, state safe, the action's failure) of control ``u`` in the current scene.

    A control that avoids failure shows the state is viable, so the candidates are tried only
    when the recorded one fails, and stop at the first that succeeds.
    """
    if failed(env.unwrapped.vehicle):
        return False, False, failed(env.unwrapped.vehicle)
    why = rollout(env, u, cf)
    if why is None:
        return True, True, None
    state_safe = any(rollout(env, c, cf) is None for c in cf.candidates)
    return False, state_safe, why


def safe_alternative(env, u_ref: np.ndarray, cf: Counterfactual) -> np.ndarray | None:
    """The candidate closest to ``u_ref`` that avoids failure (the oracle filter's choice)."""
    order = sorted(
        (c for c in cf.candidates if c is not None),
        key=lambda c: float(np.linalg.norm(np.asarray(c) - u_ref)),
    )
    for c in order:
        if rollout(env, c, cf) is None:
            return np.asarray(c, float)
    if rollout(env, None, cf) is None:
        return recovery_control(env.unwrapped.vehicle, env.unwrapped.road)
    return None

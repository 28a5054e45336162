"""Between the filter's controls and an environment's actions.

The members learned their constraints a·u + b >= 0 on controls in physical units: acceleration
in m/s² and steering in rad (``lit_safety.data.simulator.BOUNDS``). An environment's actions need
not be in those units: highway-env's ``ContinuousAction`` takes [-1, 1] and maps it onto its
``acceleration_range`` and ``steering_range``. A filter that sent its controls unconverted would
ask for 2 m/s² and get 2/5 of the env's range, or 2 × 5 m/s² the other way round. An
``ActionMap`` holds both directions, so the wrapper reads u_ref in the filter's units and sends
the filtered control in the env's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lit_safety.errors import UserError


class UnitMismatch(UserError, ValueError):
    """The filter's controls and the environment's actions cannot be matched."""


@dataclass(frozen=True)
class ActionMap:
    """``to_env``: the filter's control u [m] -> the env's action; ``from_env`` the reverse.

    ``low`` and ``high``: the controls the env can apply, in the filter's units; the wrapper
    refuses a filter whose box reaches past them, since the env would clip what the QP chose.
    """

    to_env: Callable[[np.ndarray], np.ndarray]
    from_env: Callable[[np.ndarray], np.ndarray]
    low: np.ndarray
    high: np.ndarray
    source: str = "given"

    @classmethod
    def affine(
        cls,
        action_low,
        action_high,
        control_low,
        control_high,
        clip: bool = True,
        source: str = "affine",
    ) -> ActionMap:
        """Action ``action_low`` is control ``control_low``, ``action_high`` is ``control_high``,
        linear between (highway-env's ``lmap``). ``clip``: actions outside the range are clipped
        first, as the env clips them.
        """
        a_lo, a_hi, c_lo, c_hi = (
            np.asarray(v, float) for v in (action_low, action_high, control_low, control_high)
        )
        if np.any(a_hi <= a_lo) or np.any(c_hi <= c_lo):
            raise UnitMismatch(f"{source}: an empty range ({a_lo}..{a_hi} -> {c_lo}..{c_hi})")
        scale = (c_hi - c_lo) / (a_hi - a_lo)

        def from_env(action):
            a = np.asarray(action, float)
            a = np.clip(a, a_lo, a_hi) if clip else a
            return c_lo + (a - a_lo) * scale

        def to_env(u):
            a = a_lo + (np.asarray(u, float) - c_lo) / scale
            return np.clip(a, a_lo, a_hi)

        return cls(to_env, from_env, c_lo, c_hi, source)

    @classmethod
    def identity(cls, low, high, source: str = "identity") -> ActionMap:
        """An env that takes the filter's units as they are, able to apply ``low``..``high``."""
        lo, hi = np.asarray(low, float), np.asarray(high, float)
        return cls(
            lambda u: np.clip(np.asarray(u, float), lo, hi),
            lambda a: np.asarray(a, float),
            lo,
            hi,
            source,
        )

    @classmethod
    def for_env(cls, env) -> ActionMap:
        """Read from the env: highway-env's ``ContinuousAction`` with both
        axes; refused otherwise.
        """
        space = getattr(env, "action_space", None)
        action_type = getattr(env.unwrapped, "action_type", None)
        name = type(action_type).__name__ if action_type is not None else None
        if name == "ContinuousAction":
            if not (action_type.longitudinal and action_type.lateral):
                raise UnitMismatch(
                    f"{env.unwrapped.spec.id if env.unwrapped.spec else 'env'}: ContinuousAction "
                    f"with longitudinal={action_type.longitudinal}, lateral={action_type.lateral} "
                    "takes one axis; the filter's controls are (acceleration m/s², steering rad). "
                    "Configure both axes, or pass action_map=ActionMap(to_env, from_env, low, high)"
                )
            ranges = np.array([action_type.acceleration_range, action_type.steering_range], float)
            return cls.affine(
                [-1, -1],
                [1, 1],
                ranges[:, 0],
                ranges[:, 1],
                action_type.clip,
                source="highway-env ContinuousAction",
            )
        raise UnitMismatch(
            f"the units of this env's actions are unknown (action type {name or 'none'}, action "
            f"space {space}); the filter's controls are (acceleration m/s², steering rad). Pass "
            "action_map=ActionMap.identity(low, high) for an env that takes those units, or "
            "ActionMap.affine(...) / ActionMap(to_env, from_env, low, high) for another"
        )

    def check_covers(self, low, high) -> None:
        """Refuse a filter box that the env cannot apply in full, naming both ranges."""
        lo, hi = np.asarray(low, float), np.asarray(high, float)
        tol = 1e-9 * np.maximum(1.0, np.abs(np.concatenate([lo, hi])).max())
        if lo.shape != self.low.shape:
            raise UnitMismatch(
                f"the filter has {lo.size} controls, the env's actions ({self.source}) "
                f"{self.low.size}"
            )
        if np.any(lo < self.low - tol) or np.any(hi > self.high + tol):
            raise UnitMismatch(
                f"the filter's box {lo.tolist()}..{hi.tolist()} reaches past what the env applies "
                f"({self.source}: {self.low.tolist()}..{self.high.tolist()}); the env would clip "
                "what the QP chose. Give the filter a box inside the env's: "
                "ensemble.safety_filter(bounds=[low, high])"
            )

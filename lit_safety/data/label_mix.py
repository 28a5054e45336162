"""What the counterfactual labels are about: the share of unsafe actions by what the recorded
control runs into, and by how hard the driver steers and accelerates.

highway-env's kinematic bicycle carries out any steering, so a control can ask a lateral
acceleration no tyre gives (``simulator.lateral_acceleration``). Where most unsafe actions ask
more than ``TYRE_LIMIT``, the labels are about the steering rather than the traffic;
``lit-safety data --label_mix true`` shows which.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from lit_safety.data.labels import COUNTERFACTUAL, EGO
from lit_safety.data.segments import read_counterfactual_lines
from lit_safety.data.simulator import TYRE_LIMIT, lateral_acceleration
from lit_safety.errors import DataError

LATERAL_BINS = (0.0, 4.0, TYRE_LIMIT, 16.0, math.inf)  # [m/s²]
ACCELERATION_BINS = (-math.inf, -3.0, 0.0, 2.0, math.inf)  # [m/s²]


def failures(root, frames: pd.DataFrame) -> np.ndarray:
    """Per frame of ``frames`` (a ScenarioSet's), what its recorded control runs into:
    ``collision``, ``off_road`` or "" (safe), from the counterfactual label files.
    """
    out = np.full(len(frames), "", dtype=object)
    for (stype, scenario), g in frames.groupby(["scenario_type", "scenario"], sort=False):
        lines = read_counterfactual_lines(root / stype / EGO / COUNTERFACTUAL / f"{scenario}.txt")
        out[g.index.to_numpy()] = [lines[f][2] if f in lines else "" for f in g.frame]
    return out


def label_mix(action_safe, failure, acceleration, lateral) -> pd.DataFrame:
    """Per failure kind and per control bin (right-closed: (4, 8] holds 8): the frames, and the
    share of them that are unsafe actions (and by which failure). Every input is per frame.
    """
    unsafe = ~np.asarray(action_safe, bool)
    failure = np.asarray(failure, object)
    kinds = sorted(set(failure[unsafe]) - {""})

    def row(group: str, label: str, mask: np.ndarray) -> dict:
        n = int(mask.sum())
        share = lambda m: round(100 * float(m.sum()) / n, 1) if n else float("nan")  # noqa: E731
        return {
            "group": group,
            "bin": label,
            "frames": n,
            "unsafe actions %": share(mask & unsafe),
            **{f"{k} %": share(mask & unsafe & (failure == k)) for k in kinds},
        }

    rows = [row("all frames", "", np.ones(len(unsafe), bool))]
    for group, values, edges in (
        ("lateral acceleration asked [m/s²]", np.asarray(lateral, float), LATERAL_BINS),
        ("acceleration [m/s²]", np.asarray(acceleration, float), ACCELERATION_BINS),
    ):
        for j, (lo, hi) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
            first = j == 0  # the first bin holds its lower edge too
            above = values >= lo if first else values > lo
            label = f"{'[' if first else '('}{lo:g}, {hi:g}]"
            rows.append(row(group, label, above & (values <= hi)))
    return pd.DataFrame(rows)


def dataset_label_mix(scenarios, speed: np.ndarray) -> pd.DataFrame:
    """``label_mix`` of a ScenarioSet with counterfactual labels; ``speed`` [frames] in m/s."""
    f = scenarios.frames
    if "action_safe" not in f:
        raise DataError(f"{scenarios.root}: the label mix needs per-frame counterfactual labels")
    # to 0.01 m/s²: the label files' steering has 5 decimals, so a control held at a limit of
    # 8 m/s² reads back as 8 ± 0.001 and stays in its bin
    lateral = np.round(lateral_acceleration(speed, f.u1.to_numpy()), 2)
    return label_mix(
        f.action_safe.to_numpy(), failures(scenarios.root, f), f.u0.to_numpy(), lateral
    )

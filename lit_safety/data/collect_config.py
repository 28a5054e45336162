"""What a highway-env collection depends on, and its checks before anything is written."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from lit_safety.config import ConfigError, is_number, require, require_positive
from lit_safety.data.labels import DataError, read_json_mapping
from lit_safety.data.simulator import (
    IND_TYPES,
    MOTION_TRAIL,
    OOD_TYPES,
    Counterfactual,
    make_env,
)

FOLLOWER_STREAM = 1  # the followers' random stream of an episode's seed


@dataclass
class CollectConfig:
    out: str  # the dataset folder to write (DeepAccident layout)
    # highway-env scenario types to collect (the towns)
    scenario_types: list[str] = field(default_factory=lambda: [*IND_TYPES, "two-way", "exit"])
    episodes_per_type: int = 20  # episodes of each scenario type
    seconds: float = 15.0  # each episode's length
    after_crash_frames: int = 4  # frames kept after a crash (unsafe states)
    policy_hz: int = 5  # control steps (frames) a second
    sim_hz: int = 15  # simulation steps a second
    view_size: int = 64  # camera view, pixels a side
    # each camera frame also shows the renders 1 and 2 policy steps before, at these weights, so
    # that one frame shows how the ego and the traffic move (speeds decide safety); [] for none
    motion_trail: list[float] = field(default_factory=lambda: list(MOTION_TRAIL))
    vehicles: int = 20  # other vehicles (highway, two-way, exit)
    aggressive_fraction: float = 0.8  # episodes whose driver is aggressive (crashes more)
    explore_rate: float = 0.2  # per step: hold a random control for a few steps, any scene
    # [m/s²] the driver steers no harder than this lateral acceleration at its speed, exploration
    # included (8: a real tyre's limit, about 0.8 g); null: up to highway-env's steering range
    max_lateral_accel: float | None = None
    # cars placed behind the ego at each reset that follow close and react late (data/followers.py):
    # braking hard without cause gets the ego rear-ended. 0: highway-env's traffic alone
    followers: int = 0
    labels: str = "counterfactual"  # or "rule": the paper's pre-collision rule on the flags only
    seed: int = 0  # every episode's seed derives from it
    workers: int = 2  # collecting processes
    # of each type's episodes, the last train_episodes are train, the val_episodes before them
    # val, and the first ones (the rest) test: more training episodes leave val and test as they
    # were. Written as train.txt / val.txt / test.txt (OOD types are held out by the reader)
    train_episodes: int = 24
    val_episodes: int = 8  # each type's val episodes, just before its train ones

    def check(self) -> None:
        """Every value in range and every scenario type known, before anything is written."""
        src = "collect"
        require_positive(
            src,
            {
                "episodes_per_type": self.episodes_per_type,
                "policy_hz": self.policy_hz,
                "sim_hz": self.sim_hz,
                "workers": self.workers,
                "view_size": self.view_size,
            },
            1,
        )
        require_positive(src, {"seconds": self.seconds}, 0.2)
        require_positive(src, {"seed": self.seed}, 0)
        require(
            not Path(self.out).exists() or Path(self.out).is_dir(),
            src,
            "out",
            "a folder to collect into (this path is a file)",
            self.out,
        )
        require_positive(
            src,
            {
                "vehicles": self.vehicles,
                "followers": self.followers,
                "after_crash_frames": self.after_crash_frames,
                "train_episodes": self.train_episodes,
                "val_episodes": self.val_episodes,
            },
            0,
        )
        require(self.view_size >= 16, src, "view_size", "at least 16 pixels", self.view_size)
        require(
            self.sim_hz >= self.policy_hz,
            src,
            "sim_hz",
            f">= policy_hz ({self.policy_hz})",
            self.sim_hz,
        )
        for field_, v in (
            ("aggressive_fraction", self.aggressive_fraction),
            ("explore_rate", self.explore_rate),
        ):
            require(
                isinstance(v, int | float) and 0 <= v <= 1, src, field_, "a fraction in [0, 1]", v
            )
        limit = self.max_lateral_accel
        require(
            limit is None or (is_number(limit) and limit > 0),
            src,
            "max_lateral_accel",
            "a lateral acceleration > 0 in m/s², or null for none",
            limit,
        )
        require(
            self.labels in ("counterfactual", "rule"),
            src,
            "labels",
            "counterfactual or rule",
            self.labels,
        )
        trail = self.motion_trail
        require(
            isinstance(trail, list | tuple)
            and all(is_number(w) and w >= 0 for w in trail)
            and sum(trail) < 1,
            src,
            "motion_trail",
            "weights >= 0 that sum to less than 1",
            trail,
        )
        types = self.scenario_types
        require(isinstance(types, list), src, "scenario_types", "a list of names", types)
        unknown = [t for t in types if t not in (*IND_TYPES, *OOD_TYPES)]
        require(
            not unknown and bool(types),
            src,
            "scenario_types",
            f"names among {', '.join((*IND_TYPES, *OOD_TYPES))}",
            unknown or self.scenario_types,
        )

    def settings(self) -> dict:
        """What the data depends on (not where it goes or how many workers write it)."""
        d = asdict(self)
        for k in (
            "out",
            "workers",
            "episodes_per_type",
            "scenario_types",
            "train_episodes",
            "val_episodes",
        ):
            d.pop(k)
        if self.max_lateral_accel is None:  # datasets collected before it keep their settings
            d.pop("max_lateral_accel")
        if not self.followers:  # the same
            d.pop("followers")
        else:
            from lit_safety.data.followers import Follower

            d["follower"] = Follower.describe()
        if self.labels == "counterfactual":
            d["counterfactual"] = Counterfactual().describe()
        return d

    def env(self, scenario_type: str):
        return make_env(scenario_type, self.policy_hz, self.sim_hz, self.seconds, self.vehicles)

    def start(self, scenario_type: str, seed: int):
        """An environment of ``scenario_type`` reset with ``seed``, its followers placed (from
        their own stream of ``seed``: the driver's draws are those of a dataset without them).
        """
        env = self.env(scenario_type)
        env.reset(seed=seed)
        if self.followers:
            import numpy as np

            from lit_safety.data.followers import place_followers

            place_followers(env, self.followers, np.random.default_rng([seed, FOLLOWER_STREAM]))
        return env

    @classmethod
    def of_dataset(cls, data) -> CollectConfig:
        """The settings a collected dataset was made with (its ``dataset.json``): an env made
        from them renders as the members' training data was rendered.
        """
        return cls(**replay_settings(data))


def replay_settings(data) -> dict:
    """The collector's settings of a collected dataset (its ``dataset.json``), checked as a
    collection's are, to replay its scenarios as they were seen.
    """
    path = Path(data) / "dataset.json"
    if not path.exists():
        raise DataError(f"{path}: no such file (collect the dataset first)")
    settings = read_json_mapping(path).get("settings")
    if not isinstance(settings, dict):
        raise DataError(
            f"{path}: settings: expected a mapping of the collector's settings, got {settings!r}"
        )
    collect = {k: v for k, v in settings.items() if k in CollectConfig.__dataclass_fields__}
    collect["out"] = str(data)
    collect.setdefault("motion_trail", [])  # collected before the cameras showed motion
    try:
        CollectConfig(**collect).check()
    except ConfigError as e:
        raise DataError(f"{path}: settings: {e}") from None
    return collect

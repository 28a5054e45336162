"""A tiny, seeded dataset in DeepAccident's real layout, with values the tests know.

Three towns, one accident and one normal scenario each, six cameras of 32x18 JPEGs, label files
whose first line is ``vx vy`` (vx = frame number / 10, vy = town number), meta files, split files
and the authors' ``{split}_revised.txt`` lists.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from lit_safety.data.scenarios import DEEPACCIDENT_CAMERAS

WINDOW = 5


@dataclass
class FakeSpec:
    towns: tuple[str, ...] = ("Town01", "Town02", "Town03")
    frames: int = 20
    collision_frame: int = 12  # in accident scenarios
    split_of_town: dict = field(
        default_factory=lambda: {"Town01": "train", "Town02": "val", "Town03": "test"}
    )

    def scenarios(self):
        for t, town in enumerate(self.towns):
            for kind in ("accident", "normal"):
                stype = f"type001_subtype000{t + 1}_{kind}"
                name = (
                    f"{town}_type001_subtype000{t + 1}_scenario{0 if kind == 'accident' else 1:05d}"
                )
                yield stype, name, town, kind == "accident", t + 1

    def revised_rows(self):
        """(split, line) pairs: pre-collision and collision segments, plus normal ones."""
        for stype, name, town, accident, _ in self.scenarios():
            split = self.split_of_town[town]
            if accident:
                c = self.collision_frame
                yield split, f"{stype} ego_vehicle {name} {c - 5} {c - 1} 2"
                yield split, f"{stype} ego_vehicle {name} {c} {c + 4} 1"
                yield split, f"{stype} ego_vehicle {name} 0 4 0"
            else:
                for s in range(0, self.frames - WINDOW + 1, WINDOW):
                    yield split, f"{stype} ego_vehicle {name} {s} {s + 4} 0"


def make_fake_deepaccident(
    root: Path, spec: FakeSpec, collision_flags: bool = True, image_size: tuple[int, int] = (32, 18)
) -> Path:
    """``image_size`` other than 32x18: the random pixels upscaled smoothly (benchmarks: JPEGs
    that compress and decode like photographs at DeepAccident's 1600x900)."""
    rng = np.random.default_rng(0)
    for stype, name, _, accident, town_no in spec.scenarios():
        ego = root / stype / "ego_vehicle"
        for cam in DEEPACCIDENT_CAMERAS:
            (ego / cam / name).mkdir(parents=True)
            for f in range(spec.frames):
                pixels = rng.integers(0, 255, (18, 32, 3), dtype=np.uint8)
                img = Image.fromarray(pixels)
                if image_size != (32, 18):
                    img = img.resize(image_size, Image.Resampling.BILINEAR)
                img.save(ego / cam / name / f"{name}_{f:03d}.jpg")
        (ego / "label" / name).mkdir(parents=True)
        for f in range(spec.frames):
            objects = "car 4.0 0.5 0 4.5 2.0 1.5 0.0 1.0 0.0 7 120 1\n"
            ego_line = f"car 0 0 0 4.5 2.0 1.5 0 {f / 10} 0 -100 0 1\n"
            (ego / "label" / name / f"{name}_{f:03d}.txt").write_text(
                f"{f / 10} {town_no}\n{ego_line}{objects}"
            )
        if collision_flags:
            (ego / "collision").mkdir(exist_ok=True)
            c = spec.collision_frame if accident else spec.frames + 1
            flags = "".join(f"{f} {int(f >= c)}\n" for f in range(spec.frames))
            (ego / "collision" / f"{name}.txt").write_text(flags)
        (root / stype / "meta").mkdir(parents=True, exist_ok=True)
        collided = "7 car" if accident else "-1 -1"
        (root / stype / "meta" / f"{name}.txt").write_text(f"clear noon {collided} {spec.frames}\n")
    splits: dict[str, list[str]] = {}
    for stype, name, town, _, _ in spec.scenarios():
        splits.setdefault(spec.split_of_town[town], []).append(f"{stype} {name}")
    for split, lines in splits.items():
        (root / f"{split}.txt").write_text("\n".join(lines) + "\n")
    revised: dict[str, list[str]] = {}
    for split, line in spec.revised_rows():
        revised.setdefault(split, []).append(line)
    for split, lines in revised.items():
        (root / f"{split}_revised.txt").write_text("\n".join(lines) + "\n")
    return root


def make_fake_with_gaps(root: Path, frames: int = 100, seed: int = 0) -> Path:
    """A fake DeepAccident whose frames are unsafe iff the car in the label file is closer than
    6 m ahead, the gap drawn at random per frame: per-frame counterfactual labels that the
    objects decide and the controls do not.
    """
    from lit_safety.data.labels import COUNTERFACTUAL

    spec = FakeSpec(frames=frames)
    root = make_fake_deepaccident(root, spec)
    for f in root.glob("*_revised.txt"):
        f.unlink()  # per-frame counterfactual labels instead of the segment lists
    rng = np.random.default_rng(seed)
    for stype, name, *_ in spec.scenarios():
        ego = root / stype / "ego_vehicle"
        rows = []
        for i in range(spec.frames):
            gap = float(rng.uniform(2, 12))
            path = ego / "label" / name / f"{name}_{i:03d}.txt"
            control, ego_line, _ = path.read_text().splitlines()
            path.write_text(f"{control}\n{ego_line}\ncar {gap} 0 0 4.5 2.0 1.5 0 -3 0 7 120 1\n")
            rows.append(f"{i} {int(gap >= 6)} {int(gap >= 6)} {'-' if gap >= 6 else 'collision'}\n")
        (ego / COUNTERFACTUAL).mkdir(exist_ok=True)
        (ego / COUNTERFACTUAL / f"{name}.txt").write_text("".join(rows))
    return root

"""The demo pipeline's stages at toy size, in one process: wall time per stage and peak memory.

The full ``make demo`` prints its own stage times and writes them into its report; this one
runs in a minute so that ``make bench`` can show where a demo's time goes without twenty."""

from __future__ import annotations

import csv
import datetime
import json
import os
import resource
import tempfile
from pathlib import Path

from tests.bench.record import record


def main() -> None:
    from lit_safety.demo import run_demo
    from tests.test_demo import tiny_demo

    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp}/mlruns/mlflow.db"
        os.environ["LIT_SAFETY_WEIGHTS"] = f"{tmp}/weights"
        cfg = tiny_demo(Path(tmp))
        first = run_demo(cfg, log=lambda *a, **k: None)
        second = run_demo(cfg, log=lambda *a, **k: None)
    print(
        "toy demo (3 scenario types x 4 episodes, 2 methods x 2 backbones, 2 trials each), "
        "seconds per stage:"
    )
    print(
        "  "
        + ", ".join(f"{k} {v:.1f}" for k, v in first.items())
        + f"; total {sum(first.values()):.0f} s"
    )
    print(f"  second run (everything current): {sum(second.values()):.1f} s of stage work")
    print(
        f"  peak resident memory: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} "
        "MB"
    )
    for stage, seconds in first.items():
        record(f"toy demo stage {stage}", seconds, "s", settings="tests.test_demo.tiny_demo")
    record("toy demo, second run", sum(second.values()), "s", "first run", sum(first.values()))
    full_demo()


def full_demo(data: Path = Path("data/highway-demo")) -> None:
    """The last ``make demo``'s stage times (its ``.stages.json``), per episode or per frame,
    where this checkout has run one: ``make bench`` does not run the 20-minute demo itself."""
    stages = data.with_name(data.name + ".stages.json")
    if not stages.exists():
        print(f"  no {stages}: run make demo for the full demo's stage times")
        return
    from lit_safety.data.scenarios import read_scenarios

    s = read_scenarios(data)
    episodes, frames = len(s.frames.groupby(["scenario_type", "scenario"])), len(s.frames)
    loop = _closed_loop_episodes()
    per = {"collect": (episodes, "episode"), "embed": (frames, "frame")}
    if loop:
        per["closed-loop"] = (loop, "filter-episode")
    line = []
    day = datetime.date.fromtimestamp(stages.stat().st_mtime).isoformat()
    for stage, entry in json.loads(stages.read_text()).items():
        seconds = float(entry["seconds"])
        record(f"demo stage {stage}", seconds, "s", settings=f"{data}, last run {day}")
        if stage in per:
            n, unit = per[stage]
            record(f"demo stage {stage}, per {unit}", 1e3 * seconds / n, "ms", settings=str(data))
        line.append(f"{stage} {seconds:.0f} s")
    print(f"  the last make demo here ({episodes} episodes, {frames} frames): " + ", ".join(line))


def _closed_loop_episodes() -> int:
    """Filter-episodes the demo's closed loop ran (its episodes file), 0 where it has not."""
    path = Path("reports/demo/closed_loop_episodes.csv")
    if not path.exists():
        return 0
    with path.open() as f:
        return sum(1 for _ in csv.DictReader(f))


if __name__ == "__main__":
    main()

"""The demo pipeline's stages at toy size, in one process: wall time per stage and peak memory.

The full ``make demo`` prints its own stage times and writes them into its report; this one
runs in a minute so that ``make bench`` can show where a demo's time goes without twenty."""

from __future__ import annotations

import os
import resource
import tempfile
from pathlib import Path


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


if __name__ == "__main__":
    main()

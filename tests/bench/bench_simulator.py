"""The simulator's cost: one collection episode per IND scenario type (render, driver and
counterfactual labels) and one counterfactual rollout, with highway-env's own lanes and clips as
the baseline, in the same process, alternating. Both must write the same bytes."""

from __future__ import annotations

import hashlib
import statistics
import tempfile
import time
from pathlib import Path

TYPES = ("highway", "merge", "roundabout", "intersection")


def _episodes(fast: bool) -> tuple[float, str]:
    import lit_safety.data.traffic as traffic
    from lit_safety.data.highway import CollectConfig, run_episode

    traffic.FAST = fast
    cfg = CollectConfig(out="unused", seconds=8.0, view_size=64, workers=1)
    digest, t0 = hashlib.sha256(), time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for i, stype in enumerate(TYPES):
            run_episode(cfg, stype, 0, Path(tmp) / str(i))
        seconds = time.perf_counter() - t0
        for f in sorted(Path(tmp).rglob("*")):
            if f.is_file():
                digest.update(f.read_bytes())
    return seconds, digest.hexdigest()


def _rollouts(fast: bool, n: int = 40) -> float:
    import numpy as np

    import lit_safety.data.traffic as traffic
    from lit_safety.data.collect_config import CollectConfig
    from lit_safety.data.simulator import Counterfactual, advance, rollout

    traffic.FAST = fast
    env = CollectConfig(out="unused").env("highway")
    env.reset(seed=0)
    for _ in range(5):
        advance(env, np.zeros(2))
    cf, u = Counterfactual(), np.array([1.0, 0.0])
    t0 = time.perf_counter()
    for _ in range(n):
        rollout(env, u, cf)
    env.close()
    return (time.perf_counter() - t0) / n


def main(rounds: int = 3) -> None:
    _episodes(True)  # imports and first renders, outside the timings
    times: dict[bool, list[float]] = {False: [], True: []}
    digests: dict[bool, set[str]] = {False: set(), True: set()}
    roll: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(rounds):
        for fast in (False, True):
            s, d = _episodes(fast)
            times[fast].append(s)
            digests[fast].add(d)
            roll[fast].append(_rollouts(fast))
    base, fast = (statistics.median(times[k]) for k in (False, True))
    rb, rf = (1000 * statistics.median(roll[k]) for k in (False, True))
    same = digests[False] == digests[True] and len(digests[True]) == 1
    print(
        f"collection, one 8 s episode of each of {', '.join(TYPES)} (median of {rounds}, one process):"
    )
    print(f"  highway-env's lanes and clips {base:.1f} s, traffic.speed_up {fast:.1f} s: {base / fast:.2f}x; "
          f"same bytes written: {same}")  # fmt: skip
    print(
        f"  one 2 s counterfactual rollout on highway: {rb:.1f} ms against {rf:.1f} ms: {rb / rf:.2f}x"
    )


if __name__ == "__main__":
    main()

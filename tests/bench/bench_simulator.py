"""The simulator's cost: one collection episode per IND scenario type (render, driver and
counterfactual labels) and one counterfactual rollout, in one process, alternating between
highway-env as it is (rollouts copying every vehicle of the scene), with intersection rules
that predict each vehicle once (the code before), with rollouts that copy the near vehicles
only, with the faster lane geometry and clips, with the bounded closest-lane lookup, and with
the ego's predictions sharing its road, and with far pairs skipped by the collision check too
(``traffic.speed_up``). All must write the same
bytes. Timed in process CPU seconds (one thread): on this shared machine wall time varied by
40 % between passes of the same work."""

from __future__ import annotations

import hashlib
import statistics
import tempfile
import time
from pathlib import Path

from tests.bench.record import record

TYPES = ("highway", "merge", "roundabout", "intersection")
# (copy near vehicles only, predict once, fast geometry, bounded closest lanes, the ego's
# prediction sharing its road, far pairs skipped by the collision check), each mode adding one
MODES = {
    "highway-env as it is": (False, False, False, False, False, False),
    "+ rules predicted once": (False, True, False, False, False, False),
    "+ near vehicles copied": (True, True, False, False, False, False),
    "+ lane geometry and clips": (True, True, True, False, False, False),
    "+ closest lanes bounded": (True, True, True, True, False, False),
    "+ ego prediction, road shared": (True, True, True, True, True, False),
    "+ near collisions only": (True, True, True, True, True, True),
}
ALL = (True, True, True, True, True, True)


def _set(mode: tuple[bool, ...]) -> None:
    import lit_safety.data.traffic as traffic

    (
        traffic.COPY_NEAR_ONLY,
        traffic.PREDICT_ONCE,
        traffic.FAST_GEOMETRY,
        traffic.BOUNDED_LANES,
        traffic.SHARED_ROAD_PREDICTION,
        traffic.NEAR_COLLISIONS,
    ) = mode


def _episodes(mode) -> tuple[float, str]:
    from lit_safety.data.highway import CollectConfig, run_episode

    _set(mode)
    cfg = CollectConfig(out="unused", seconds=8.0, view_size=64, workers=1)
    digest, t0 = hashlib.sha256(), time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        for i, stype in enumerate(TYPES):
            run_episode(cfg, stype, 0, Path(tmp) / str(i))
        seconds = time.process_time() - t0
        for f in sorted(Path(tmp).rglob("*")):
            if f.is_file():
                digest.update(f.read_bytes())
    return seconds, digest.hexdigest()


def _rollouts(mode, n: int = 100) -> float:
    import numpy as np

    from lit_safety.data.collect_config import CollectConfig
    from lit_safety.data.simulator import Counterfactual, advance, rollout

    _set(mode)
    env = CollectConfig(out="unused").env("highway")
    env.reset(seed=0)
    for _ in range(5):
        advance(env, np.zeros(2))
    cf, u = Counterfactual(), np.array([1.0, 0.0])
    t0 = time.process_time()
    for _ in range(n):
        rollout(env, u, cf)
    env.close()
    return (time.process_time() - t0) / n


def main(rounds: int = 3) -> None:
    _episodes(ALL)  # imports and first renders, outside the timings
    times = {m: [] for m in MODES}
    roll = {m: [] for m in MODES}
    digests = set()
    for _ in range(rounds):
        for name, mode in MODES.items():
            s, d = _episodes(mode)
            times[name].append(s)
            digests.add(d)
            roll[name].append(_rollouts(mode))
    _set(ALL)
    base = statistics.median(times[next(iter(MODES))])
    print(
        f"one 8 s collection episode of each of {', '.join(TYPES)}, and one 2 s counterfactual "
        f"rollout on highway, CPU time (median of {rounds}, one process, alternating):"
    )
    for name in MODES:
        s, r = statistics.median(times[name]), 1000 * statistics.median(roll[name])
        print(f"  {name:30s} episodes {s:5.1f} s ({base / s:.2f}x)  rollout {r:5.1f} ms")
        settings = f"CPU time, one 8 s episode of each of {', '.join(TYPES)}; median of {rounds}"
        anchor = next(iter(MODES))
        record(f"simulator episodes, {name}", s, "s", anchor, base, settings)
    print(f"  every mode wrote the same bytes: {len(digests) == 1}")


if __name__ == "__main__":
    main()

"""Two closed-loop runs that drove the same episodes, paired episode by episode: the ninth
pre-registered test's pools against the eighth's (docs: the closed loop, "The ninth").

    python experiments/paired_runs.py experiments/results/ema-rate-pools \
        experiments/results/powered-recipe-rate-pools

In each run the learned filter's failures are averaged over its pools per episode (the filters
named ``recipe@...``), and so are those of their random braking (``random-brake:...``). Prints
new - old of the failure rate and of the gap to random braking, with 95 % intervals from 2,000
resamples of episodes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from lit_safety.stats import Resamples, paired_mean

EPISODE = ["scenario_type", "episode", "seed"]


def pooled(run: Path, prefix: str) -> pd.Series:
    """Per episode, the failure rate of the run's filters whose names start with ``prefix``."""
    episodes = pd.read_csv(next(run.glob("closed_loop_episodes.csv*")))
    return episodes[episodes["filter"].str.startswith(prefix)].groupby(EPISODE).failed.mean()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("new", type=Path, help="a run's folder (its closed_loop_episodes.csv[.gz])")
    p.add_argument("old", type=Path, help="the run it is paired with, on the same episodes")
    p.add_argument("--filter", default="recipe@", help="the learned filters' name prefix")
    p.add_argument("--baseline", default="random-brake:", help="their random twins' prefix")
    args = p.parse_args()
    new, old = (pooled(run, args.filter) for run in (args.new, args.old))
    new_random, old_random = (pooled(run, args.baseline) for run in (args.new, args.old))
    if not new.index.equals(old.index.sort_values()) or not new.index.equals(new_random.index):
        raise SystemExit(f"{args.new} and {args.old} did not drive the same episodes")
    r = Resamples.draw([f"{t}/{e}/{s}" for t, e, s in new.index], 2000, seed=0)
    for what, a, b in (
        ("failure rate", new, old.reindex(new.index)),
        ("gap to random braking", new - new_random, (old - old_random).reindex(new.index)),
    ):
        c = paired_mean(r, a.to_numpy(), b.to_numpy())
        print(f"{what}, new - old: {c.delta:+.3f} [{c.ci[0]:+.3f}, {c.ci[1]:+.3f}]")


if __name__ == "__main__":
    main()

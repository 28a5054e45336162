"""Two trainings' pools of the same pairs, their mean members paired on the same frames: what a
recipe change did to each pool (experiments/member_recipe.md, the moving average).

    python experiments/pool_compare.py demo demo-ema --methods dh,dh-polytope

For each method x backbone of the ensembles spec, the mean member's IND test (and val) balanced
action accuracy in each pool, and new - old with its 95 % interval from the spec's scenario
resamples. Reads the member outputs that ``lit-safety ensembles`` cached, scoring those it lacks.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from lit_safety.ensembles.build import score_members
from lit_safety.ensembles.spec import load_spec, resolve
from lit_safety.members import client
from lit_safety.outputs import labels, member_decisions
from lit_safety.stats import drawn_each, interval


def mean_member(bank, split: str, refs) -> tuple[float, np.ndarray]:
    """The mean balanced action accuracy of ``refs`` on ``split``, and its resampled values."""
    outputs = bank.splits[split]
    safe = labels(outputs, "action").numpy()
    decisions = [
        member_decisions(outputs.select([bank.index[r.key]]), "action")[0][0].numpy() for r in refs
    ]
    drawn = drawn_each(bank.resamples[split], decisions, safe)
    return float(np.mean([d.point for d in drawn])), np.mean([d.draws for d in drawn], 0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("old", help="the pool before the change, e.g. demo")
    p.add_argument("new", help="the pool after it, e.g. demo-ema")
    p.add_argument("--methods", default="dh,dh-polytope")
    p.add_argument("--spec", default="sweeps/ensembles-demo.yaml", help="data, splits, backbones")
    args = p.parse_args()
    spec = load_spec(args.spec)
    registry = client()
    pools = {
        (pool, method, backbone): resolve({"model": f"{method}-{backbone}", "pool": pool}, registry)
        for pool in (args.old, args.new)
        for method in args.methods.split(",")
        for backbone in spec.backbones
    }
    if missing := [k for k, refs in pools.items() if not refs]:
        raise SystemExit(f"no registered members for (pool, method, backbone) {missing}")
    refs = list(dict.fromkeys(r for rs in pools.values() for r in rs))
    cache = Path(spec.reports) / spec.name / "cache"
    bank = score_members(spec, refs, cache, log=lambda *a, **k: None)
    for split in ("val", "test"):
        for method in args.methods.split(","):
            for backbone in spec.backbones:
                old, old_draws = mean_member(bank, split, pools[(args.old, method, backbone)])
                new, new_draws = mean_member(bank, split, pools[(args.new, method, backbone)])
                lo, hi = interval(new_draws - old_draws)
                print(
                    f"{split} {method}-{backbone}: {100 * old:.1f} -> {100 * new:.1f}, "
                    f"{100 * (new - old):+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"
                )


if __name__ == "__main__":
    main()

"""The members of a demo run against the issue's bars: each method's best member (chosen on
val) and its mean member on IND test, beside the linear probe's 95 % interval.

    python experiments/member_check.py sweeps/ensembles-demo.yaml

Reads the ensembles run's cached member outputs (``reports/<name>/cache``), so it fits nothing
but the baselines it finds cached too.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from lit_safety.ensembles.build import score_members
from lit_safety.ensembles.scoring import best_member
from lit_safety.ensembles.spec import load_spec, resolve_all
from lit_safety.members import client
from lit_safety.outputs import labels, member_decisions
from lit_safety.stats import accuracy_intervals, balanced_accuracy


def main(path: str) -> None:
    spec = load_spec(path)
    pools, _ = resolve_all(spec, client())
    refs = [r for rs in pools.values() for r in rs]
    bank = score_members(
        spec, refs, Path(spec.reports) / spec.name / "cache", log=lambda *a, **k: None
    )
    val, test = bank.splits["val"], bank.splits["test"]
    safe = labels(test, "action").numpy()

    def acc(key):
        return balanced_accuracy(
            member_decisions(test.select([bank.index[key]]), "action")[0][0].numpy(), safe
        )

    for b in spec.backbones:
        probe = f"linear-probe:{b}"
        dec = member_decisions(test.select([bank.index[probe]]), "action")[0][0].numpy()
        ci = accuracy_intervals(bank.resamples["test"], dec, safe)["balanced"]
        print(f"{probe}: {acc(probe):.3f} [{ci[0]:.3f}, {ci[1]:.3f}]")
    vision = [
        r
        for label, rs in pools.items()
        if not label.startswith("reference:")
        for r in rs
        if r.head == "member"
    ]
    print(f"mean of the {len(vision)} vision members: {np.mean([acc(r.key) for r in vision]):.3f}")
    for method in spec.methods:
        keys = [r.key for r in vision if r.method == method]
        best = keys[best_member(val.select([bank.index[k] for k in keys]), "action")]
        print(
            f"{method}: best on val {best} {acc(best):.3f}; mean "
            f"{np.mean([acc(k) for k in keys]):.3f}"
        )


if __name__ == "__main__":
    main(sys.argv[1])

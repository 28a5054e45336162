"""Ensemble cost at DeepAccident test size: filling the member-output
cache, then the Table 1 grid.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from lit_safety.data.synthetic import SyntheticDataModule
from lit_safety.ensembles.build import Bank, table1
from lit_safety.ensembles.spec import EnsembleSpec, MemberRef
from lit_safety.outputs import Outputs, member_outputs
from lit_safety.stats import Resamples, accuracy_intervals
from lit_safety.train import TrainConfig, build_model
from tests.bench.record import record

RESAMPLES = 2000

METHODS, BACKBONES, POOL = ("idbf", "sablas", "dh"), ("vc1-vitb", "clip-vit-b32"), 5


def fake_bank(segments: int, t: int = 5, seed: int = 0):
    """Outputs of 30 members whose errors are partly shared, as a real pool's are."""
    g = torch.Generator().manual_seed(seed)
    refs, parts = [], []
    safe = torch.rand(segments, generator=g) > 0.2
    truth = torch.where(safe, 1.0, -1.0)[:, None].expand(segments, t)
    for m in METHODS:
        for b in BACKBONES:
            for k in range(POOL):
                ref = MemberRef(f"{m}-{b}", str(k + 1), m, b, "member", "", f"run{m}{b}{k}")
                refs.append(ref)
                action = truth + 1.2 * torch.randn(segments, t, generator=g)
                state = (
                    torch.full_like(action, float("nan"))
                    if m == "dh"
                    else truth + torch.randn(segments, t, generator=g)
                )
                a = torch.randn(segments, t, 2, generator=g)
                parts.append(
                    Outputs(
                        [ref.key],
                        torch.tensor([m != "dh"]),
                        state[None],
                        a[None],
                        action[None],
                        action[None],
                        safe[:, None].expand(segments, t),
                        safe[:, None].expand(segments, t),
                        torch.arange(segments),
                    )
                )
    stacked = Outputs.stack(parts)
    pools = {
        f"{m}-{b}": [r for r in refs if r.method == m and r.backbone == b]
        for m in METHODS
        for b in BACKBONES
    }
    scenarios = np.arange(segments) // 8  # 8 segments per scenario, as DeepAccident's
    bank = Bank(
        {"val": stacked, "test": stacked},
        {r.key: i for i, r in enumerate(refs)},
        {"val": scenarios, "test": scenarios},
    )
    return bank, pools


def main(segments: int = 8000) -> None:
    dm = SyntheticDataModule(segments * 5, 6, 768, batch_size=512)  # test split ~ segments
    dm.setup()
    model = build_model(TrainConfig(method="idbf", backbone="synthetic"), dm)
    loader = dm.loader("test")
    t = time.perf_counter()
    member_outputs(model, loader, "m:1")
    one = time.perf_counter() - t
    record("member-output cache, one member, one split", one, "s", settings="iDBF, 6 x 768")
    n_test = len(dm.splits["test"])
    print(
        f"member-output cache: {one:.2f} s per member per split ({n_test} segments, 6 x 768, iDBF "
        "incl. ∇B); "
        f"30 members x 3 splits ~ {one * 90:.0f} s, once"
    )
    bank, pools = fake_bank(segments)
    t = time.perf_counter()
    bank.draw(RESAMPLES)
    draw = time.perf_counter() - t
    fresh = bank.resamples
    spec = EnsembleSpec(
        name="bench",
        data="",
        pool="p",
        methods=list(METHODS),
        backbones=list(BACKBONES),
        bootstrap=RESAMPLES,
    )
    for label, weights in (
        ("without weighted rows", None),
        ("all rows", {"steps": 300, "lr": 0.05}),
    ):
        spec.aggregations = ["majority", "uniform", *(["weighted"] if weights else [])]
        spec.weights = weights or {}
        runs = []
        for _ in range(3):  # the median of 3, as this shared machine's speed drifts
            for r in fresh.values():  # each run from cold: no member's terms cached before
                r.cache.clear()
            t = time.perf_counter()
            rows = table1(spec, pools, bank)
            runs.append(time.perf_counter() - t)
        elapsed = float(np.median(runs))
        settings = f"{segments} segments, 1000 scenarios, 30 members, {RESAMPLES} resamples"
        record(f"Table 1, {len(rows)} rows", elapsed, "s", "target", 1.0, settings)
        print(
            f"Table 1 from cached outputs, {segments} segments "
            f"({len(bank.resamples['test'].names)} scenarios) x 30 "
            f"members, {len(rows)} rows ({label}), {RESAMPLES} scenario-level resamples, each "
            "ensemble row with "
            f"its intervals, Δ vs mean and Δ vs best member: {elapsed:.2f} s (+ {draw:.2f} s to "
            f"draw the counts once); median of 3 runs ({', '.join(f'{x:.2f}' for x in runs)} s)"
        )
    # the lever: one counts matrix shared by every row, against a draw per interval (same figures)
    out = bank.splits["test"]
    decision, safe = (out.action[0][:, :-1] >= 0).numpy(), out.action_safe[:, :-1].numpy()
    shared = bank.resamples["test"]
    t = time.perf_counter()
    for _ in range(20):
        a = accuracy_intervals(shared, decision, safe)
    t_shared = (time.perf_counter() - t) / 20
    t = time.perf_counter()
    for _ in range(5):
        b = accuracy_intervals(Resamples.draw(bank.scenarios["test"], RESAMPLES, 0), decision, safe)
    t_fresh = (time.perf_counter() - t) / 5
    assert a == b
    print(
        f"one interval, {RESAMPLES} resamples: shared counts {1000 * t_shared:.1f} ms, a fresh "
        "draw each "
        f"{1000 * t_fresh:.1f} ms ({t_fresh / t_shared:.1f}x)"
    )


if __name__ == "__main__":
    main()

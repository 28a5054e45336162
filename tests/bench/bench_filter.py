"""Filter latency per call (1, 5, 30 constraints) per solver, with cvxpy as the baseline a user
would
reach for; batched throughput for 10k states; closed-loop steps per second."""

from __future__ import annotations

import collections
import itertools
import time
from functools import partial
from pathlib import Path

import numpy as np

from lit_safety.filter import qp
from lit_safety.filter.qp import solve
from lit_safety.filter.safety_filter import SafetyFilter
from tests.bench.record import record

LO, HI = np.array([-5.0, -0.8]), np.array([5.0, 0.8])


TARGET_US = {1: 5.0, 30: 20.0}  # issue 38: one QP and 30 rows through qp.solve, batch 1


def instances(n: int, k: int, seed: int = 0):
    """Random feasible QPs (every row holds at a point p of the box), so no path times its
    fallback; u_ref may lie outside the box."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        A = rng.normal(size=(k, 2))
        p = rng.uniform(LO, HI)
        out.append((rng.uniform(-7, 7, 2) * [1, 0.2], A, -(A @ p) + np.abs(rng.normal(size=k))))
    return out


def per_call(fn, cases, repeat: int = 3) -> float:
    """Median over ``repeat`` passes of the mean seconds per call."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        for case in cases:
            fn(*case)
        times.append((time.perf_counter() - t) / len(cases))
    return float(np.median(times))


def daqp_direct():
    """daqp called directly, as a user would: min ½u'(2I)u - 2u_ref'u s.t. the box (as simple
    bounds) and -b <= A u, with no KKT check and no fallback."""
    try:
        import daqp
    except ImportError:
        return None
    H = np.ascontiguousarray(2 * np.eye(2))

    def run(ur, Ai, bi):
        upper = np.concatenate([HI, np.full(len(bi), 1e30)])
        lower = np.concatenate([LO, -bi])
        return daqp.solve(H, -2 * ur, np.ascontiguousarray(Ai), upper, lower)[0]

    return run


def cvxpy_solver(k: int):
    """The baseline a user would write: one parametrised cvxpy problem, re-solved per call."""
    try:
        import cvxpy as cp
    except ImportError:
        return None
    u, u_ref, A, b = cp.Variable(2), cp.Parameter(2), cp.Parameter((k, 2)), cp.Parameter(k)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(u - u_ref)), [A @ u + b >= 0, u >= LO, u <= HI])

    def run(ur, Ai, bi):
        u_ref.value, A.value, b.value = ur, Ai, bi
        problem.solve()
        return u.value

    return run


def main() -> None:
    print("per-call QP latency on feasible instances (u in 2-D with a box), median of 3 passes:")
    for k in (1, 5, 30):
        cases = instances(300 if k > 1 else 1000, k, k)
        paths = ["auto", "exact", "daqp", *(["closed-form"] if k == 1 else [])]
        times = {
            p: per_call(lambda u, A, b, p=p: solve(u, A, b, LO, HI, solver=p), cases) for p in paths
        }
        if k > 1 and qp._qp2d is not None:  # the compiled path against the Python one it mirrors
            compiled, qp._qp2d = qp._qp2d, None
            try:
                times["auto, pure Python"] = per_call(lambda u, A, b: solve(u, A, b, LO, HI), cases)
            finally:
                qp._qp2d = compiled
        line = ", ".join(f"{p} {t * 1e6:.1f} µs" for p, t in times.items())
        settings = f"{k} rows, 2-D, box, feasible, 1 thread"
        auto = times["auto"] * 1e6
        direct = daqp_direct()
        anchors = {"target": TARGET_US.get(k)}
        if "auto, pure Python" in times:
            anchors["the pure-Python path"] = times["auto, pure Python"] * 1e6
        if direct is not None:
            anchors["daqp called directly"] = per_call(direct, cases) * 1e6
            line += f"; daqp called directly {anchors['daqp called directly']:.1f} µs"
        base = cvxpy_solver(k)
        if base is not None:
            anchors["cvxpy parametrised"] = per_call(base, cases[:50], repeat=1) * 1e6
        for anchor, value in anchors.items():
            if value is not None:
                record("qp.solve auto, one QP", auto, "µs", anchor, value, settings)
        if base is None:
            print(f"  {k:2d} constraints: {line} (cvxpy not installed: the baseline is skipped)")
            continue
        ref = anchors["cvxpy parametrised"] / 1e6
        print(
            f"  {k:2d} constraints: cvxpy (parametrised) {ref * 1e6:.0f} µs; {line}; "
            f"cvxpy/auto = {ref / times['auto']:.0f}x"
        )
    one_d(LO[:1], HI[:1])
    rng = np.random.default_rng(0)
    n = 10_000
    a, b = rng.normal(size=(5, n, 2)), rng.normal(size=(5, n)) * 2
    u_ref = rng.uniform(-6, 6, (n, 2)) * [1, 0.15]
    for agg, solver in (("average", "auto"), ("average", "daqp"), ("majority", "auto")):
        f = SafetyFilter([None] * 5, (LO, HI), agg, solver=solver)
        t = time.perf_counter()
        f.filter(a, b, u_ref)
        dt = time.perf_counter() - t
        print(
            f"  batched, {n} states x 5 members, {agg} ({solver}): {dt:.3f} s = {n / dt:,.0f} "
            "states/s"
        )

    step_latency()


def one_d(lo: np.ndarray, hi: np.ndarray) -> None:
    """The 1-D QP of the closed loop's longitudinal metric: ``auto`` against the daqp path."""
    for k in (1, 5):
        cases = [(u[:1], A[:, :1], b) for u, A, b in instances(300, k, 100 + k)]
        auto, daqp = (
            per_call(lambda u, A, b, p=p: solve(u, A, b, lo, hi, solver=p), cases)
            for p in ("auto", "daqp")
        )
        settings = f"{k} rows, 1-D (the longitudinal metric), box, 1 thread"
        record("qp.solve auto, one 1-D QP", auto * 1e6, "µs", "daqp path", daqp * 1e6, settings)
        print(f"  {k:2d} constraints, 1-D: auto {auto * 1e6:.1f} µs, daqp {daqp * 1e6:.1f} µs")


def percentiles(fn, n: int = 400, passes: int = 3) -> tuple[float, float]:
    """(p50, p99) in ms of ``fn()``: ``n`` calls per pass after a warm-up, the quietest of
    ``passes`` passes (the one with the lowest p50: this machine is shared)."""
    best = (np.inf, np.inf)
    for _ in range(passes):
        for _ in range(20):
            fn()
        times = []
        for _ in range(n):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        p50, p99 = 1e3 * float(np.median(times)), 1e3 * float(np.quantile(times, 0.99))
        best = min(best, (p50, p99))
    return best


def one_step(flt, batch, u_ref):
    h = flt.heads(batch)
    return flt.filter(h.a, h.b, u_ref)


def sliding_step(flt, batch, u_ref):
    """A step as ``OnlineFilter`` takes it: one new frame in the window, the rest cached."""
    keys = itertools.count()
    window = collections.deque([next(keys) for _ in range(5)], maxlen=5)

    def step():
        window.append(next(keys))
        return one_step(flt, {**batch, "frame_ids": list(window)}, u_ref)

    return step


def ae_conv():
    """The pre-trained ae-conv, or where none is (a fresh machine) the same encoder with random
    weights: latency does not depend on what the weights are."""
    import json
    import tempfile

    from safetensors.torch import save_file

    from lit_safety.backbones import MissingWeights, create_backbone
    from lit_safety.backbones.autoencoder import conv_encoder

    try:
        return create_backbone("ae-conv"), ""
    except MissingWeights:
        with tempfile.TemporaryDirectory() as tmp:  # loaded at construction: the files can go
            folder = Path(tmp)
            save_file(conv_encoder(256).state_dict(), folder / "ae-conv.safetensors")
            (folder / "ae-conv.json").write_text(json.dumps({"latent": 256, "image_size": 64}))
            backbone = create_backbone("ae-conv", weights=str(folder / "ae-conv.safetensors"))
        return backbone, " (random weights: no pre-trained ae-conv on this machine)"


def recipe(method: str) -> dict:
    """The shipped recipe's member shape (``sweeps/demo.yaml``'s ``fixed``, latent the largest of
    its search choices), as the method takes it: the members the demo's closed loop drives."""
    import yaml

    from lit_safety.methods import method_class

    sweep = yaml.safe_load(
        (Path(__file__).resolve().parents[2] / "sweeps" / "demo.yaml").read_text()
    )
    hparams = dict(sweep.get("fixed") or {})
    latent = (sweep.get("search") or {}).get("latent", {}).get("choices")
    if latent:
        hparams["latent"] = max(latent)
    allowed = method_class(method).hyperparameter_names()
    return {k: v for k, v in hparams.items() if k in allowed}


def step_latency() -> None:
    """One closed-loop step per component, for 1, 5 and 15 members (iDBF and SABLAS, the demo's
    shapes: 5 cameras x 256, a window of 5): the backbone on 5 views, the heads stacked against
    one member at a time (the baseline), and the QP of the average and of the majority vote."""
    import torch
    from PIL import Image

    from lit_safety.methods import create_method

    torch.set_num_threads(1)
    print(
        "per-step latency, 1 thread, p50 / p99 in ms, quietest of 3 passes (window 5, 5 cameras x "
        "256, batch 1):"
    )
    backbone, note = ae_conv()
    views = [Image.fromarray(np.full((64, 64, 3), 90 + 20 * i, np.uint8)) for i in range(5)]
    with torch.no_grad():
        p50, p99 = percentiles(
            lambda: backbone(torch.stack([backbone.preprocess(v) for v in views])), 100
        )
    print(f"  backbone ae-conv, 5 views: {p50:.2f} / {p99:.2f}{note}")
    torch.manual_seed(0)
    batch = {"embeddings": {"ae-conv": torch.randn(1, 5, 5, 256)}, "controls": torch.randn(1, 5, 2)}
    u_ref = np.array([[2.0, 0.1]])
    shapes = (("create_method's defaults", lambda m: {}), ("the shipped recipe", recipe))
    for label, hparams in shapes:
        print(f"  members of {label}: {recipe('idbf') if hparams is recipe else 'defaults'}")
        for n in (1, 5, 15):
            members = [
                create_method(
                    m := ("idbf", "sablas")[i % 2],
                    backbone="ae-conv",
                    embed_dim=256,
                    num_cameras=5,
                    **hparams(m),
                ).eval()
                for i in range(n)
            ]
            heads_and_qp(members, batch, u_ref, n, label)


def heads_and_qp(members, batch, u_ref, n: int, shape: str = "") -> None:
    """One line: the heads stacked and one at a time, the QP, and both, per aggregation."""
    import torch

    from lit_safety.filter.heads import MemberHeads

    stacked, loop = MemberHeads(members), MemberHeads(members, stack=False)
    with torch.no_grad():
        s50, s99 = percentiles(partial(stacked, batch))
        l50, l99 = percentiles(partial(loop, batch), 100)
    line = (
        f"  {n:2d} members: heads stacked {s50:.2f} / {s99:.2f}, "
        f"one at a time {l50:.2f} / {l99:.2f} ({l50 / s50:.1f}x)"
    )
    for agg in ("average", "majority"):
        flt = SafetyFilter(members, (LO, HI), agg)
        h = flt.heads(batch)
        q50, q99 = percentiles(partial(flt.filter, h.a, h.b, u_ref))
        both50, both99 = percentiles(partial(one_step, flt, batch, u_ref))
        slide50, slide99 = percentiles(sliding_step(flt, batch, u_ref))
        settings = f"{n} members of {shape}, {agg}, batch 1, window 5, 1 thread"
        record("heads + QP p99, one new frame a step", slide99, "ms", "target", 1.0, settings)
        record(
            "heads + QP p99, one new frame a step", slide99, "ms", "every frame", both99, settings
        )
        record(
            "heads + QP p50, one new frame a step", slide50, "ms", "every frame", both50, settings
        )
        line += (
            f"; QP {agg} {q50:.3f} / {q99:.3f}, heads + QP {both50:.2f} / {both99:.2f}, "
            f"sliding (one new frame a step) {slide50:.2f} / {slide99:.2f}"
        )
    print(line, flush=True)


if __name__ == "__main__":
    main()

"""Build every ensemble a spec names from registered pools, and score it (paper Tables 1, 2).

Each member passes over each split once (``outputs.cached_outputs``); every row after that is
tensor arithmetic over the stacked outputs, so the whole Table 1 grid costs one pass per member.
"""

from __future__ import annotations

import itertools
import statistics
from dataclasses import dataclass

from lit_safety.ensembles import create_aggregator
from lit_safety.ensembles.metrics import (
    EIR_LAMBDA,
    accuracies,
    bootstrap_accuracy,
    eir,
    frames,
    relu_loss,
    zero_one_loss,
)
from lit_safety.ensembles.outputs import Outputs, cached_outputs
from lit_safety.ensembles.spec import EnsembleSpec, MemberRef

AGGREGATIONS = {
    "majority": "Majority voting",
    "uniform": "Averaging (w=1/N)",
    "weighted": "Weighted averaging",
}
METHOD_COMBOS = (("idbf",), ("sablas",), ("dh",), ("sablas", "idbf", "dh"), ("sablas", "idbf"))


@dataclass
class Bank:
    """Stacked outputs of every member, per split, and where each member sits."""

    splits: dict[str, Outputs]
    index: dict[str, int]

    def pick(self, split: str, refs: list[MemberRef]) -> Outputs:
        return self.splits[split].select([self.index[r.key] for r in refs])


def score_members(spec: EnsembleSpec, refs: list[MemberRef], cache_dir, log=print) -> Bank:
    """Load each member once, run it once per split, and stack the results."""
    from lit_safety.data.datamodule import SafetyDataModule
    from lit_safety.members import load_member

    modules: dict[str, SafetyDataModule] = {}
    per_split: dict[str, list[Outputs]] = {}
    for ref in refs:
        model, _ = load_member(ref.name, version=ref.version)
        backbone = model.hparams.backbone
        if backbone not in modules:
            modules[backbone] = SafetyDataModule(spec.data, [backbone], spec.store_root, ood_towns=spec.ood_towns,
                                                 split_seed=spec.split_seed, batch_size=512)  # fmt: skip
            modules[backbone].setup()
        dm = modules[backbone]
        for split in ("val", *dm.test_split_names):
            context = (
                f"{dm.dataset_hash}|{split}|{spec.split_seed}|{sorted(spec.ood_towns)}|{ref.run_id}"
            )
            per_split.setdefault(split, []).append(
                cached_outputs(model, dm.loader(split), ref.key, context, cache_dir)
            )
        log(f"[ensembles] scored {ref.key} ({backbone})", flush=True)
    splits = {s: Outputs.stack(parts) for s, parts in per_split.items() if len(parts) == len(refs)}
    return Bank(splits, {r.key: i for i, r in enumerate(refs)})


def mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), statistics.pstdev(values) if len(values) > 1 else 0.0


def member_scores(out: Outputs) -> dict[str, list[float]]:
    t = out.action.shape[-1]
    fa, fs = frames("action", t), frames("state", t)
    rows: dict[str, list[float]] = {k: [] for k in ("ss", "su", "as", "au")}
    for i in range(out.n):
        a_safe, a_unsafe = accuracies(out.action[i][:, fa] >= 0, out.action_safe[:, fa])
        rows["as"].append(a_safe)
        rows["au"].append(a_unsafe)
        if out.is_cbf[i]:
            s_safe, s_unsafe = accuracies(out.state[i][:, fs] >= 0, out.state_safe[:, fs])
            rows["ss"].append(s_safe)
            rows["su"].append(s_unsafe)
    return rows


def ensemble_scores(agg, out: Outputs, n_boot: int) -> dict:
    """Accuracies, EIR and intervals of one ensemble on one split."""
    d = agg.decide(out)
    t = out.action.shape[-1]
    fa, fs = frames("action", t), frames("state", t)
    row: dict = {}
    row["action_safe"], row["action_unsafe"] = accuracies(d.action[:, fa], out.action_safe[:, fa])
    row["action_ci"] = bootstrap_accuracy(d.action[:, fa], out.action_safe[:, fa], n_boot)
    if agg.kind == "average":
        members = relu_loss(out.action[..., fa], out.action_safe[:, fa], EIR_LAMBDA)
        row["action_eir"] = eir(
            members, relu_loss(d.action_value[:, fa], out.action_safe[:, fa], EIR_LAMBDA)
        )
    else:
        members = zero_one_loss(out.action[..., fa] >= 0, out.action_safe[:, fa])
        row["action_eir"] = eir(members, zero_one_loss(d.action[:, fa], out.action_safe[:, fa]))
    if d.state is not None:
        cbf = out.state[out.is_cbf][..., fs]
        safe = out.state_safe[:, fs]
        row["state_safe"], row["state_unsafe"] = accuracies(d.state[:, fs], safe)
        row["state_ci"] = bootstrap_accuracy(d.state[:, fs], safe, n_boot)
        if agg.kind == "average":
            row["state_eir"] = eir(
                relu_loss(cbf, safe, EIR_LAMBDA), relu_loss(d.state_value[:, fs], safe, EIR_LAMBDA)
            )
        else:
            row["state_eir"] = eir(
                zero_one_loss(cbf >= 0, safe), zero_one_loss(d.state[:, fs], safe)
            )
    if "m3_called" in d.extra:
        row["m3_calls"] = float(d.extra["m3_called"][:, fa].float().mean())
    return row


def aggregator(name: str, spec: EnsembleSpec, bank: Bank, refs: list[MemberRef]):
    agg = create_aggregator(name, **(spec.weights if name == "weighted" else {}))
    agg.fit(bank.pick("val", refs))  # learned weights see validation only
    return agg


def table1(
    spec: EnsembleSpec, pools: dict[str, list[MemberRef]], bank: Bank, split: str = "test"
) -> list[dict]:
    rows = []
    backbone_combos = [(b,) for b in spec.backbones] + (
        [tuple(spec.backbones)] if len(spec.backbones) > 1 else []
    )
    for agg_name, label in AGGREGATIONS.items():
        for methods in METHOD_COMBOS:
            if not set(methods) <= set(spec.methods):
                continue
            for backbones in backbone_combos:
                refs = [r for m in methods for b in backbones for r in pools[f"{m}-{b}"]]
                agg = aggregator(agg_name, spec, bank, refs)
                scores = ensemble_scores(agg, bank.pick(split, refs), spec.bootstrap)
                rows.append({"group": label, "aggregation": agg_name, "methods": "-".join(m.upper() for m in methods),
                             "backbones": "+".join(backbones), "backbone_set": list(backbones), "members": len(refs), **scores,
                             **({"weights": agg.learned.tolist()} if agg_name == "weighted" else {})})  # fmt: skip
    rows += [member_row(refs, bank, split) for refs in pools.values()]
    return rows


def member_row(refs: list[MemberRef], bank: Bank, split: str) -> dict:
    """Mean ± std over a pool's members, as the paper's member and large-model rows."""
    s = member_scores(bank.pick(split, refs))
    head = refs[0].head
    group = "Member models" if head == "member" else f"Large single models ({head})"
    row = {"group": group, "aggregation": "member", "methods": refs[0].method.upper(), "backbones": refs[0].backbone,
           "members": len(refs)}  # fmt: skip
    for key, values in (("action_safe", s["as"]), ("action_unsafe", s["au"]), ("state_safe", s["ss"]),
                        ("state_unsafe", s["su"])):  # fmt: skip
        if values:
            row[key], row[f"{key}_std"] = mean_std(values)
    return row


def table2(spec: EnsembleSpec, pools, bank: Bank) -> list[dict]:
    backbone = spec.table2.get("backbone", spec.backbones[0])
    rows = []
    for method in spec.table2.get("methods", [m for m in ("sablas", "idbf") if m in spec.methods]):
        refs = pools[f"{method}-{backbone}"]
        for split, name in (("test", "IND"), ("ood_test", "OOD")):
            if split not in bank.splits:
                continue
            row = {"method": method.upper(), "test_set": name, "backbone": backbone}
            for agg_name in ("majority", "uniform"):
                s = ensemble_scores(
                    aggregator(agg_name, spec, bank, refs), bank.pick(split, refs), 0
                )
                row[f"{agg_name}_state_eir"] = s.get("state_eir")
                row[f"{agg_name}_action_eir"] = s["action_eir"]
            rows.append(row)
    return rows


def consensus(spec: EnsembleSpec, pools, picks, bank: Bank, split: str = "test") -> list[dict]:
    m3 = [r for refs in pools.values() for r in refs if r.head == "member"]
    rows = []
    for setting, roles in picks.items():
        results = []
        for m1, m2 in itertools.product(roles["m1"], roles["m2"]):
            agg = create_aggregator("consensus", m1=m1.key, m2=m2.key, m3=[r.key for r in m3])
            keys = list(dict.fromkeys([m1, m2, *m3]))
            results.append(ensemble_scores(agg, bank.pick(split, keys), 0))
        row = {"setting": setting, "combinations": len(results)}
        for key in ("action_safe", "action_unsafe", "m3_calls"):
            row[key], row[f"{key}_std"] = mean_std([r[key] for r in results])
        rows.append(row)
    return rows


def claims(t1: list[dict], t2: list[dict], cons: list[dict]) -> list[dict]:
    """The paper's claims, checked on this data, with the numbers behind each verdict."""
    out = []
    members = {
        (r["methods"], r["backbones"]): r
        for r in t1
        if r["aggregation"] == "member" and r["group"] == "Member models"
    }
    single = [
        r for r in t1 if r["aggregation"] != "member" and (r["methods"], r["backbones"]) in members
    ]
    ok = [r for r in single if r["action_safe"] >= members[(r["methods"], r["backbones"])]["action_safe"]
          and r["action_unsafe"] >= members[(r["methods"], r["backbones"])]["action_unsafe"]]  # fmt: skip
    out.append({"claim": "an ensemble is at least as good as its mean member on safe and unsafe action accuracy",
                "holds": bool(single) and len(ok) >= len(single) / 2, "evidence": f"{len(ok)} of {len(single)} single-pair ensembles"})  # fmt: skip
    multi = [r for r in t1 if r["aggregation"] != "member" and len(r.get("backbone_set", [])) > 1]
    wins = 0
    for r in multi:
        parts = [x for x in t1 if x["aggregation"] == r["aggregation"] and x["methods"] == r["methods"]
                 and len(x.get("backbone_set", [])) == 1 and x["backbone_set"][0] in r["backbone_set"]]  # fmt: skip
        bal = lambda x: (x["action_safe"] + x["action_unsafe"]) / 2  # noqa: E731
        wins += bal(r) >= statistics.fmean(bal(p) for p in parts)
    out.append({"claim": "a multi-backbone ensemble is at least as good as the single-backbone ones (balanced action accuracy vs their mean)",
                "holds": bool(multi) and wins >= len(multi) / 2, "evidence": f"{wins} of {len(multi)} multi-backbone ensembles"})  # fmt: skip
    eirs = [
        (r["test_set"], k, v)
        for r in t2
        for k, v in r.items()
        if k.endswith("_eir") and v is not None
    ]
    positive = [e for e in eirs if e[2] > 0]
    out.append({"claim": "EIR > 0 on IND and on OOD test data", "holds": bool(eirs) and len(positive) == len(eirs),
                "evidence": f"{len(positive)} of {len(eirs)} EIR values in Table 2 are positive"})  # fmt: skip
    calls = {r["setting"]: r["m3_calls"] for r in cons}
    if {"specialized", "non_specialized"} <= set(calls):
        out.append({"claim": "consensus calls M3 less often with non-specialized members",
                    "holds": calls["non_specialized"] < calls["specialized"],
                    "evidence": f"M3 calls: specialized {calls['specialized']:.1%}, non-specialized {calls['non_specialized']:.1%}"})  # fmt: skip
    return out

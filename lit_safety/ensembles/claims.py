"""The paper's claims, each decided by a paired, scenario-clustered interval.

Every claim carries its sample sizes, the paired difference, its 95 % interval and one verdict:
``holds`` (the interval lies above 0), ``fails`` (below 0) or ``not significant``. Selections
(the best member, the best single-backbone ensemble) are made on the validation split only.
The averaging EIR is >= 0 by construction for a convex loss (Jensen), so it is reported as
guaranteed, never as evidence; the majority-vote EIR (0-1 loss) is the empirical test.
"""

from __future__ import annotations

import numpy as np

from lit_safety.ensembles.baselines import (
    CONTEXT,
    LINEAR_PROBE,
    OBJECTS_NAME,
    PROBES,
    PROPRIOCEPTION,
    describe,
)
from lit_safety.ensembles.baselines import NAME as CONTROL_ONLY
from lit_safety.ensembles.scoring import Bank, best_member, member_scores
from lit_safety.outputs import labels, member_decisions, member_indices
from lit_safety.stats import NOT_SIGNIFICANT, balanced_accuracy, paired_balanced

FAMILIES = {
    "vs_mean": "an ensemble beats the mean of its members (balanced action accuracy)",
    "vs_best": "an ensemble beats its best member, chosen on val (balanced action accuracy)",
}


def _claim(family: str, claim: str, c: dict, **extra) -> dict:
    return {
        "family": family,
        "claim": claim,
        "n_segments": c["n_segments"],
        "n_scenarios": c["n_scenarios"],
        "delta": c["delta"],
        "ci": c["ci"],
        "verdict": c["verdict"],
        **extra,
    }


def ensemble_claims(t1: list[dict]) -> list[dict]:
    out = []
    for row in t1:
        if row["aggregation"] == "member":
            continue
        name = f"{row['group']} {row['methods']} {row['backbones']}"
        for key, text in FAMILIES.items():
            c = row.get(f"action_{key}")
            if c:
                out.append(_claim(key, f"{name}: {text}", c, mdd=c["mdd"]))
    return out


def multi_backbone_claims(t1: list[dict]) -> list[dict]:
    """Each multi-backbone ensemble against the single-backbone one that val ranks first."""
    out = []
    for r in t1:
        if r["aggregation"] == "member" or len(r.get("backbone_set", [])) < 2:
            continue
        singles = [
            x
            for x in t1
            if x["aggregation"] == r["aggregation"]
            and x["methods"] == r["methods"]
            and len(x.get("backbone_set", [])) == 1
        ]
        if not singles or "paired" not in r:
            continue
        best = max(singles, key=lambda x: x["val_action_bal"])
        c = r["paired"].get(best["backbones"])
        if c:
            out.append(
                _claim(
                    "multi_backbone",
                    f"{r['group']} {r['methods']}: {r['backbones']} beats the best "
                    f"single backbone ({best['backbones']}, chosen on val)",
                    c,
                )
            )
    return out


def eir_claims(t2: list[dict]) -> list[dict]:
    out = []
    for r in t2:
        c = r.get("majority_action_eir_test")
        if c:
            out.append(
                _claim(
                    "eir",
                    f"majority-vote EIR > 0 (0-1 loss, empirical): {r['method']} {r['test_set']}",
                    c,
                    kind="empirical",
                )
            )
        out.append(
            {
                "family": "eir",
                "claim": f"averaging EIR >= 0: {r['method']} {r['test_set']}",
                "delta": r.get("uniform_action_eir"),
                "ci": None,
                "verdict": "holds (guaranteed)",
                "kind": "guaranteed: the ReLU loss is convex, so Jensen's inequality bounds it",
                "n_segments": None,
                "n_scenarios": None,
            }
        )
    return out


def consensus_claims(cons: list[dict]) -> list[dict]:
    calls = {r["setting"]: r for r in cons}
    if not {"specialized", "non_specialized"} <= set(calls):
        return []
    s, n = calls["specialized"], calls["non_specialized"]
    # the two call rates' intervals must not overlap for a verdict (conservative)
    verdict = (
        "holds"
        if n["m3_calls_ci"][1] < s["m3_calls_ci"][0]
        else "fails"
        if n["m3_calls_ci"][0] > s["m3_calls_ci"][1]
        else NOT_SIGNIFICANT
    )
    return [
        {
            "family": "consensus",
            "claim": "consensus calls M3 less often with non-specialized members",
            "delta": s["m3_calls"] - n["m3_calls"],
            "ci": None,
            "verdict": verdict,
            "evidence": f"M3 calls: specialized {s['m3_calls']:.1%} "
            f"{np.round(s['m3_calls_ci'], 3).tolist()}, "
            f"non-specialized {n['m3_calls']:.1%} {np.round(n['m3_calls_ci'], 3).tolist()}",
            "n_segments": None,
            "n_scenarios": None,
        }
    ]


VISION = "best vision member (chosen on val)"


def vision_members(pools: dict) -> list:
    """The vision members of the pools: every pool's member heads, no reference pool."""
    return [
        ref
        for label, refs in pools.items()
        if not label.startswith("reference:")
        for ref in refs
        if ref.head == "member"
    ]


def best_of(bank: Bank, keys: list[str]) -> str:
    """The key among ``keys`` with the best validation balanced action accuracy."""
    val = bank.splits["val"]
    return keys[best_member(val.select([bank.index[k] for k in keys]), "action")]


def vision_candidates(bank: Bank, pools: dict) -> dict[str, tuple[str, str, str]]:
    """{row label: (bank key, what it reads, its claim against the best member)}.

    The claim's text says which way the paired difference runs; "over" rows are the best
    member minus the baseline, "reach" rows too (the member should be level with a probe), and
    "perfect perception" rows are the baseline minus the member.
    """
    best = best_of(bank, [ref.key for ref in vision_members(pools)])
    rows = {
        VISION: (
            best,
            f"{bank.models[best].hparams.backbone} embeddings and u (the member's own)"
            if best in bank.models
            else "its embeddings and u",
            "",
        )
    }
    over = "vision adds over {what}: best vision member − {label}"
    plain = [
        (CONTROL_ONLY, "control only (gradient boosting)", over, "the controls alone"),
        (
            PROPRIOCEPTION,
            "proprioception: controls and ego speed (gradient boosting)",
            over,
            "what the car knows without cameras",
        ),
        (
            CONTEXT,
            "proprioception + scenario type and time (a benchmark artefact)",
            over,
            "a no-camera learner told the scenario type and time",
        ),
    ]
    for key, label, text, what in plain:
        if key in bank.index:
            rows[label] = (key, describe(key), text.format(what=what, label=label))
    for key in bank.index:
        kind, _, backbone = key.partition(":")
        if kind in PROBES:
            label = (
                f"{'linear' if kind == LINEAR_PROBE else 'gradient-boosting'} probe ({backbone})"
            )
            text = (
                f"the best member reaches what the {backbone} embeddings hold: "
                f"best vision member − {label}"
            )
            rows[label] = (key, describe(key), text)
    if OBJECTS_NAME in bank.index:
        label = "ground truth (gradient boosting on the objects and controls)"
        rows[label] = (
            OBJECTS_NAME,
            describe(OBJECTS_NAME),
            f"perfect perception beats vision: {label} − best vision member",
        )
    for label, refs in pools.items():
        if label.startswith("reference:"):
            name = f"{label[10:]} (best on val)"
            rows[name] = (
                best_of(bank, [x.key for x in refs]),
                "the label files' objects and u (a member)",
                f"perfect perception beats vision: {name} − best vision member",
            )
    return rows


def member_summary_rows(bank: Bank, pools: dict, split: str = "test") -> list[dict]:
    """The vision members as a whole beside the best one: their mean, and each method's best
    member chosen on val, on the same frames (rows of the table; no claim rests on them).
    """
    refs = vision_members(pools)
    out = bank.splits[split].select([bank.index[r.key] for r in refs])
    per_member = member_scores(out)  # each kind's lists follow member_indices
    scores = {
        kind: dict(
            zip(
                (refs[i].key for i in member_indices(out, kind)),
                per_member.get(f"{kind}_bal", []),
                strict=True,
            )
        )
        for kind in ("action", "state")
    }
    states = list(scores["state"].values())
    rows = [
        {
            "model": f"mean of the {len(refs)} vision members",
            "member": f"{len(refs)} members",
            "inputs": "each member's embeddings and u",
            "action_bal": float(np.mean(list(scores["action"].values()))),
            **({"state_bal": float(np.mean(states))} if states else {}),
        }
    ]
    methods = list(dict.fromkeys(r.method for r in refs))
    for method in methods if len(methods) > 1 else []:
        best = best_of(bank, [r.key for r in refs if r.method == method])
        row = {
            "model": f"best {method} member (chosen on val)",
            "member": best,
            "inputs": "its embeddings and u",
            "action_bal": scores["action"][best],
        }
        if best in scores["state"]:
            row["state_bal"] = scores["state"][best]
        rows.append(row)
    return rows


def vision_rows(bank: Bank, pools: dict, split: str = "test") -> tuple[list[dict], list[dict]]:
    """What vision adds: the val-selected best vision member against what a car knows without
    cameras, against what its embeddings hold (the probes) and against perfect perception
    (gradient boosting on the objects, and the ground-truth reference members), paired on the
    same segments.
    """
    r = bank.resamples[split]
    test = bank.splits[split]
    candidates = vision_candidates(bank, pools)
    safe = labels(test, "action").numpy()
    decision = {
        label: member_decisions(test.select([bank.index[key]]), "action")[0][0].numpy()
        for label, (key, _, _) in candidates.items()
    }
    rows = []
    for label, (key, inputs, _) in candidates.items():
        one = test.select([bank.index[key]])
        row = {
            "model": label,
            "member": key,
            "inputs": inputs,
            "action_bal": balanced_accuracy(decision[label], safe),
        }
        if one.is_cbf[0]:
            s_dec, _ = member_decisions(one, "state")
            row["state_bal"] = balanced_accuracy(s_dec[0].numpy(), labels(one, "state").numpy())
        rows.append(row)
    rows[1:1] = member_summary_rows(bank, pools, split)
    claims = []
    for label, (_, _, text) in candidates.items():
        if label == VISION:
            continue
        if text.startswith("perfect perception"):
            c = paired_balanced(r, decision[label], decision[VISION], safe).as_dict()
        else:
            c = paired_balanced(r, decision[VISION], decision[label], safe).as_dict()
        claims.append(_claim("vision", text, c))
    return rows, claims

"""Scoring a row of the tables: accuracies, clustered intervals, AUC, EIR, paired differences.

Every split draws its scenario-level resamples once (``Bank.resamples``); every row and every
paired comparison on that split reuses them, so a row's 2000-resample interval costs one matrix
product. States are scored on all T frames of a segment, actions on the first T-1.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import numpy as np
import torch

from lit_safety.aggregators.base import Decision
from lit_safety.metrics import EIR_LAMBDA, eir, frames, relu_loss, zero_one_loss
from lit_safety.outputs import Outputs, labels, member_decisions, member_indices
from lit_safety.stats import (
    Drawn,
    Resamples,
    accuracy_intervals,
    auc,
    balanced_accuracy,
    class_accuracies,
    drawn,
    drawn_each,
    drawn_many,
    label_masks,
    paired_against_mean,
    paired_balanced,
    paired_eir,
)

KINDS = ("action", "state")
ONE_CLASS_SHARE = 0.99  # a member answering one class on this share of the frames has collapsed


@dataclass
class Bank:
    """Stacked outputs of every member, per split, where each member sits, and the resamples."""

    splits: dict[str, Outputs]
    index: dict[str, int]
    scenarios: dict[str, np.ndarray] = field(default_factory=dict)  # scenario of each segment
    resamples: dict[str, Resamples] = field(default_factory=dict)
    datamodule: object = None  # the pools' own data (their train split fits the baselines)
    bounds: tuple | None = None  # the control box [lo, hi] of the data, if it records one
    models: dict = field(default_factory=dict)  # each member by key, loaded once per build

    def pick(self, split: str, refs) -> Outputs:
        return self.splits[split].select([self.index[r.key] for r in refs])

    def draw(self, n: int, seed: int = 0) -> None:
        self.resamples = {s: Resamples.draw(self.scenarios[s], n, seed) for s in self.splits}


def member_scores(out: Outputs, bounds=None, r: Resamples | None = None) -> dict[str, list[float]]:
    """Per member: safe and unsafe accuracy, balanced accuracy and AUC, for actions and states,
    and the fraction of safe states with an infeasible constraint (where ``bounds`` are known).
    ``r``: the split's resamples, whose cache may hold the members' confusion counts already.
    """
    rows: dict[str, list[float]] = {}
    if bounds is not None:
        rows["infeasible"] = [
            infeasible(out.a[i], out.b[i], out.state_safe, bounds) for i in range(out.n)
        ]
    for kind in KINDS:
        dec, idx = member_decisions(out, kind)
        safe = labels(out, kind).numpy()
        values = (out.action if kind == "action" else out.state)[idx][
            ..., frames(kind, out.action.shape[-1])
        ]
        counts = (
            dec.numpy()
            if r is None
            else drawn_many(r, dec.numpy(), safe, [(out.members[i], kind) for i in idx])
        )
        for d, c, v in zip(dec.numpy(), counts, values.numpy(), strict=True):
            s, u = class_accuracies(c, safe)
            for key, val in (
                ("safe", s),
                ("unsafe", u),
                ("bal", (s + u) / 2),
                ("auc", auc(v, safe)),
                ("one_class", one_class(d, safe)),
            ):
                rows.setdefault(f"{kind}_{key}", []).append(float(val))
    return rows


def one_class(decisions: np.ndarray, safe=None) -> bool:
    """Whether a member gives one answer to at least ``ONE_CLASS_SHARE`` of the scored frames
    (``safe``: labels as ``stats.label_masks`` reads them; None scores every frame): it has
    collapsed to "everything safe" (or unsafe) and tells nothing apart, whatever its balanced
    accuracy says.
    """
    decisions = np.asarray(decisions, bool)
    if safe is not None:
        decisions = decisions[label_masks(safe)[1]]
    share = float(decisions.mean()) if decisions.size else 0.5
    return max(share, 1.0 - share) >= ONE_CLASS_SHARE


@dataclass
class MemberTerms:
    """What every row holding a member reads of it, per split and kind, computed once."""

    relu_loss: torch.Tensor  # its ReLU loss (the averaging EIR's member term)
    zero_one_loss: torch.Tensor  # its 0-1 loss (the voting EIR's)
    drawn: Drawn | None  # its resampled confusion counts (Δ vs mean, the paired 0-1 EIR)


def member_terms(out: Outputs, idx: list[int], kind: str, r: Resamples | None) -> list[MemberTerms]:
    """Members ``idx``'s terms, kept in the split's resamples' cache where there are resamples;
    those not yet cached are computed together (one resampling product for all of them).
    """
    keys = [("terms", out.members[i], kind) for i in idx]
    todo = [i for i, key in zip(idx, keys, strict=True) if r is None or key not in r.cache]
    if todo:
        f = frames(kind, out.action.shape[-1])
        values = (out.action if kind == "action" else out.state)[todo][..., f]
        decisions, safe = values >= 0, labels(out, kind)
        relu, zero_one = relu_loss(values, safe, EIR_LAMBDA), zero_one_loss(decisions, safe)
        # under the keys that the best member's paired Δ reads too
        draws = (
            [None] * len(todo)
            if r is None
            else drawn_many(
                r, decisions.numpy(), safe.numpy(), [(out.members[i], kind) for i in todo]
            )
        )
        made = {i: MemberTerms(relu[j], zero_one[j], draws[j]) for j, i in enumerate(todo)}
        if r is None:
            return [made[i] for i in idx]
        for i in todo:
            r.cache[("terms", out.members[i], kind)] = made[i]
    return [r.cache[key] for key in keys]


def drawn_decisions(r: Resamples, decisions: list[Decision], out: Outputs) -> list[dict]:
    """Every ensemble's resampled confusion counts per kind ({kind: ``stats.Drawn``}), all rows
    of a table from one product per kind (``out``: any of their outputs, for the labels).
    """
    made: list[dict] = [{} for _ in decisions]
    t = out.action.shape[-1]
    for kind in KINDS:
        # the rows that decide this kind (DH members alone decide no states)
        rows = [i for i, d in enumerate(decisions) if getattr(d, kind) is not None]
        f = frames(kind, t)
        each = drawn_each(
            r, [getattr(decisions[i], kind)[:, f].numpy() for i in rows], labels(out, kind).numpy()
        )
        for i, d in zip(rows, each, strict=True):
            made[i][kind] = d
    return made


# per split, each member's validation balanced accuracy by (member, kind), under the id of the
# split's label tensor with a weak reference to it: a freed split's id, reused, is not mistaken
# for it
_VAL_SCORES: dict[int, tuple[weakref.ref, dict]] = {}


def _val_scores(labels_tensor: torch.Tensor) -> dict:
    entry = _VAL_SCORES.get(id(labels_tensor))
    if entry is None or entry[0]() is not labels_tensor:
        entry = _VAL_SCORES[id(labels_tensor)] = (weakref.ref(labels_tensor), {})
    return entry[1]


def best_member(val: Outputs, kind: str) -> int:
    """The member with the best validation balanced accuracy (never chosen on test)."""
    known = _val_scores(val.action_safe)
    f, idx = frames(kind, val.action.shape[-1]), member_indices(val, kind)
    scores = []
    for i in idx:
        key = (val.members[i], kind)
        if key not in known:
            d = (val.action if kind == "action" else val.state)[i][..., f] >= 0
            known[key] = balanced_accuracy(d.numpy(), labels(val, kind).numpy())
        scores.append(known[key])
    return idx[int(np.argmax(scores))]


def _score(kind: str, dec: Decision, f: slice) -> np.ndarray:
    """A continuous score for AUC: the ensemble's value, or its fraction of safe votes."""
    value = dec.action_value if kind == "action" else dec.state_value
    if value is not None:
        return value[:, f].numpy()
    votes = dec.extra.get(f"{kind}_votes")
    decision = dec.action if kind == "action" else dec.state
    return (votes.float().mean(0) if votes is not None else decision.float())[:, f].numpy()


def infeasible(a: torch.Tensor, b: torch.Tensor, state_safe: torch.Tensor, bounds) -> float:
    """Fraction of safe states whose constraint no control of the box
    satisfies (the QP falls back).
    """
    lo, hi = (torch.as_tensor(v, dtype=a.dtype) for v in bounds)
    best = b + torch.maximum(a * lo, a * hi).sum(-1)
    return float((best[state_safe] < 0).float().mean()) if state_safe.any() else float("nan")


def ensemble_scores(
    agg,
    out: Outputs,
    r: Resamples | None,
    val: Outputs | None = None,
    bounds=None,
    decision: Decision | None = None,
    resampled: dict[str, Drawn] | None = None,
) -> dict:
    """Accuracies, clustered intervals, AUC, EIR and paired Δs of one ensemble on one split.

    ``val``: the same members on the validation split, to pick the best member against which
    the ensemble is compared (Δ vs best); Δ vs mean compares with the members' mean.
    ``decision``: ``agg.decide(out)``, where the caller has it; ``resampled``: its resampled
    counts per kind (``drawn_decisions``), where the caller drew them with other rows'.
    """
    d = agg.decide(out) if decision is None else decision
    t = out.action.shape[-1]
    row: dict = {}
    for kind in KINDS:
        decision = d.action if kind == "action" else d.state
        if decision is None:
            continue
        f = frames(kind, t)
        dec, safe = decision[:, f].numpy(), labels(out, kind).numpy()
        own = None  # its confusion counts, resampled once
        if r is not None:
            own = resampled[kind] if resampled and kind in resampled else drawn(r, dec, safe)
        s_acc, u_acc = class_accuracies(dec if own is None else own, safe)
        row[f"{kind}_safe"], row[f"{kind}_unsafe"], row[f"{kind}_bal"] = (
            s_acc,
            u_acc,
            (s_acc + u_acc) / 2,
        )
        row[f"{kind}_auc"] = auc(_score(kind, d, f), safe)
        idx = member_indices(out, kind)
        terms = member_terms(out, idx, kind, r)
        if agg.kind == "average":  # a convex loss: Jensen makes this EIR >= 0 by construction
            ens_value = (d.action_value if kind == "action" else d.state_value)[:, f]
            row[f"{kind}_eir"] = eir(
                torch.stack([t.relu_loss for t in terms]),
                relu_loss(ens_value, labels(out, kind), EIR_LAMBDA),
            )
        else:
            row[f"{kind}_eir"] = eir(
                torch.stack([t.zero_one_loss for t in terms]),
                zero_one_loss(decision[:, f], labels(out, kind)),
            )
        if own is None:
            continue
        ci = accuracy_intervals(r, own, safe)
        row[f"{kind}_ci"] = [list(ci["safe"]), list(ci["unsafe"])]
        row[f"{kind}_bal_ci"] = list(ci["balanced"])
        theirs = [t.drawn for t in terms]
        row[f"{kind}_vs_mean"] = paired_against_mean(r, own, safe, theirs).as_dict()
        if agg.kind != "average":
            row[f"{kind}_eir_test"] = paired_eir(r, own, theirs, safe).as_dict()
        if val is not None and len(idx):
            best = best_member(val, kind)
            best_dec = ((out.action if kind == "action" else out.state)[best][:, f] >= 0).numpy()
            c = paired_balanced(r, own, best_dec, safe, (None, (out.members[best], kind)))
            row[f"{kind}_vs_best"] = {**c.as_dict(), "best": out.members[best]}
    if bounds is not None and d.a is not None:
        row["infeasible"] = infeasible(d.a, d.b, out.state_safe, bounds)
    if "m3_called" in d.extra:
        called = d.extra["m3_called"][:, frames("action", t)].numpy()
        row["m3_calls"] = float(called.mean())
        if r is not None:
            tot = r.totals(np.stack([called.sum(1), np.full(len(called), called.shape[1])], 1))
            row["m3_calls_ci"] = list(np.quantile(tot[:, 0] / tot[:, 1], [0.025, 0.975]))
    return row

"""A learned filter's members, and its operating point set by how often it intervenes.

``margin: rate:q`` is the margin at which the filter calls the logged control unsafe on a share
q of its members' training frames. A margin means different things in different trainings: at
-0.2, one pool of the every-frame recipe intervened at half the rate of three others (docs:
"Is it the recipe, or one training?"). A rate carries over, and it is read from the training
split the members record, never from the episodes the closed loop then drives.
"""

from __future__ import annotations

import json
from dataclasses import replace

import torch

from lit_safety.data.datamodule import SafetyDataModule
from lit_safety.ensembles.spec import resolve
from lit_safety.filter.filter_spec import Calibration, FilterSpec
from lit_safety.filter.policy import SpecError
from lit_safety.members import client, load_member
from lit_safety.outputs import Outputs, member_outputs


def check_one_split(name: str, refs) -> None:
    """The members of one filter were trained on one split (their ``split_hash`` tags agree)."""
    by_split: dict[str, list[str]] = {}
    for r in refs:
        if r.split_hash:
            by_split.setdefault(r.split_hash, []).append(r.key)
    if len(by_split) > 1:
        found = "; ".join(f"{h}: {', '.join(keys)}" for h, keys in by_split.items())
        raise SpecError(f"filter {name}: its members were trained on different splits ({found})")


def filter_members(f: FilterSpec):
    """(refs, models) of a learned filter's ``members``, checked to share one split."""
    refs = [r for sel in f.members or [] for r in resolve(sel, client())]
    if not refs:
        pools = sorted({str(m.get("pool")) for m in f.members or [] if "pool" in m})
        hint = (
            f" (is pool {', '.join(pools)} made? a replicate pool <sweep>-s<K> comes from "
            "`lit-safety sweep run FILE --seed K`)"
            if pools
            else ""
        )
        raise SpecError(f"filter {f.name} resolves to no registered members{hint}")
    refs = refs[:1] if f.aggregation == "member" else refs
    check_one_split(f.name, refs)
    return refs, [load_member(r.name, version=r.version)[0] for r in refs]


def last_frames(out: Outputs) -> Outputs:
    """Each segment's last frame: the one whose window the closed loop's members read."""
    t = slice(-1, None)
    return replace(
        out,
        state=out.state[:, :, t],
        a=out.a[:, :, t],
        b=out.b[:, :, t],
        action=out.action[:, :, t],
        state_safe=out.state_safe[:, t],
        action_safe=out.action_safe[:, t],
        action_scored=None,
    )


def intervention_share(aggregator, out: Outputs, margin: float) -> float:
    """The share of ``out``'s frames where the filter, at ``margin``, calls the logged control
    unsafe (every row asks a·u + b >= margin, as ``SafetyFilter``'s do).
    """
    shifted = replace(out, b=out.b - margin, action=out.action - margin)
    return float((~aggregator.decide(shifted).action).float().mean())


def least_margin(
    aggregator, out: Outputs, share: float, lo: float, hi: float, steps: int = 60
) -> float:
    """The least margin in (lo, hi] at which the filter flags at least ``share`` of the frames,
    by bisection (the share grows with the margin; share(lo) < ``share`` <= share(hi)).
    """
    for _ in range(steps):
        mid = (lo + hi) / 2
        if intervention_share(aggregator, out, mid) >= share:
            hi = mid
        else:
            lo = mid
    return hi


def margin_for_rate(aggregator, out: Outputs, rate: float) -> tuple[float, float]:
    """(margin, share): the filter flags the least share of ``out``'s frames that is at least
    ``rate``. The margin is the middle of the range that gives that share, so that no frame's
    value sits on it and the closed loop's float64 arithmetic agrees with the float32 outputs.
    """
    lo, hi = float(out.action.min()) - 1.0, float(out.action.max()) + 1.0
    first = least_margin(aggregator, out, rate, lo, hi)
    share = intervention_share(aggregator, out, first)
    n = out.action.shape[1] * out.action.shape[2]
    nxt = least_margin(aggregator, out, share + 0.5 / n, first, hi) if share < 1 else hi
    margin = (first + nxt) / 2
    return margin, intervention_share(aggregator, out, margin)


def training_outputs(
    f: FilterSpec, data: str, refs, models, modules: dict | None = None
) -> Outputs:
    """The members' outputs on the last frames of their own training split in ``data``;
    ``modules`` keeps each (backbone, split) DataModule for the next filter (pool replicas share
    one dataset read).
    """
    tags = client().get_model_version(refs[0].name, refs[0].version).tags
    if "split" not in tags:
        raise SpecError(
            f"filter {f.name}: margin {f.margin}: {refs[0].key} records no "
            "training split (trained before members kept it); give a number"
        )
    split = {k: v for k, v in json.loads(tags["split"]).items() if k != "dataset_hash"}
    parts, modules = [], {} if modules is None else modules
    for ref, model in zip(refs, models, strict=True):
        key = (model.hparams.backbone, json.dumps(split, sort_keys=True))
        if key not in modules:  # one read of the dataset per backbone and split
            modules[key] = SafetyDataModule(data, backbones=[key[0]], batch_size=512, **split)
            modules[key].setup()
        dm = modules[key]
        if ref.split_hash and dm.split_hash != ref.split_hash:
            raise SpecError(
                f"filter {f.name}: margin {f.margin}: {ref.key} was trained on "
                f"another dataset or split than {data} gives"
            )
        parts.append(member_outputs(model, dm.loader("train"), ref.key))
    return last_frames(Outputs.stack(parts))


def set_operating_points(filters: list[FilterSpec], data: str, log=print) -> None:
    """Each learned filter with ``margin: rate:q`` gets the margin that intervenes on a share q
    of its training frames (in place; ``calibration`` records how it was found).
    """
    modules: dict = {}
    for f in filters:
        q = f.margin_rate
        if q is None:
            continue
        refs, models = filter_members(f)
        out = training_outputs(f, data, refs, models, modules)
        with torch.no_grad():
            margin, share = margin_for_rate(f.aggregator([r.key for r in refs]), out, q)
        f.calibration = Calibration(rate=q, margin=margin, share=share, frames=out.action.shape[1])
        f.margin = margin
        log(
            f"[closed-loop] {f.name}: margin {margin:+.4f} intervenes on {share:.3f} of "
            f"{out.action.shape[1]} training frames (rate:{q})",
            flush=True,
        )

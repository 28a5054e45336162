"""Build every ensemble a spec names from registered pools, and score it (paper Tables 1, 2).

Each member passes over each split once (``outputs.cached_outputs``); every row after that is
tensor arithmetic over the stacked outputs, so the whole Table 1 grid costs one pass per member.
"""

from __future__ import annotations

import itertools

import numpy as np

from lit_safety.aggregators import aggregator_title, create_aggregator
from lit_safety.aggregators.averaging import WeightedAverage
from lit_safety.data.datamodule import SafetyDataModule
from lit_safety.data.labels import DataError
from lit_safety.data.objects import OBJECTS
from lit_safety.data.scenarios import read_scenarios
from lit_safety.data.store import EmbeddingStore, store_path
from lit_safety.ensembles.baselines import (
    PROBES,
    available,
    baseline_outputs,
    describe,
    probe_name,
)
from lit_safety.ensembles.registered import row_alias
from lit_safety.ensembles.scoring import Bank, drawn_decisions, ensemble_scores, member_scores
from lit_safety.ensembles.spec import EnsembleSpec, MemberRef, SpecError
from lit_safety.members import load_member, registered_name
from lit_safety.outputs import Outputs, cached_outputs, labels
from lit_safety.stats import balanced_accuracy, paired_balanced


def score_members(spec: EnsembleSpec, refs: list[MemberRef], cache_dir, log=print) -> Bank:
    """Load each member once, run it once per split, and stack the results.

    The baselines (``baselines``) are fitted on the same training split and join the bank as
    members: ``control-only``, and where the label files have object lines ``proprioception``,
    ``proprioception+context`` and ``objects-gbm``; each backbone's two probes. Every
    segment's scenario is kept for the clustered resamples.
    """
    modules: dict[str, SafetyDataModule] = {}
    per_split: dict[str, list[Outputs]] = {}
    models = {}
    for ref in refs:
        model = models[ref.key] = load_member(ref.name, version=ref.version)[0]
        backbone = model.hparams.backbone
        if backbone not in modules:
            modules[backbone] = spec.datamodule([backbone], batch_size=512)
            modules[backbone].setup()
        dm = modules[backbone]
        if ref.split_hash and ref.split_hash != dm.split_hash:
            raise SpecError(
                f"{ref.key} was trained on another split (split_hash {ref.split_hash}) than "
                f"{spec.source} gives ({dm.split_hash}: {dm.split_fingerprint()}); "
                "its scores would include scenarios it was trained on"
            )
        for split in ("val", *dm.test_split_names):
            context = (
                f"{dm.dataset_hash}|{split}|{spec.split_seed}|{sorted(spec.ood_towns)}|{ref.run_id}"
            )
            per_split.setdefault(split, []).append(
                cached_outputs(model, dm.loader(split), ref.key, context, cache_dir)
            )
        log(f"[ensembles] scored {ref.key} ({backbone})", flush=True)
    dm = next(iter(modules.values()))
    # the scene baselines on the first backbone's module (they read no embedding), the probes
    # on each backbone's own
    fits = [(dm, name) for name in available(dm.scenarios)]
    # (not of the references' object lines, whose learners are the perfect-perception rows)
    fits += [
        (m, probe_name(kind, b)) for b, m in modules.items() if b != OBJECTS for kind in PROBES
    ]
    names = [name for _, name in fits]
    for module, name in fits:
        for split, out in baseline_outputs(
            module, list(per_split), cache_dir=cache_dir, name=name
        ).items():
            per_split[split].append(out)
        log(f"[ensembles] scored the {name} baseline ({describe(name)})", flush=True)
    splits = {
        s: Outputs.stack(parts)
        for s, parts in per_split.items()
        if len(parts) == len(refs) + len(names)
    }
    keys = [r.key for r in refs] + names
    scenarios = {
        s: dm.segments.scenario.to_numpy()[out.segment.numpy()] for s, out in splits.items()
    }
    bounds = dm.scenarios.info.get("control_bounds")
    bank = Bank(
        splits,
        {k: i for i, k in enumerate(keys)},
        scenarios,
        datamodule=dm,
        bounds=bounds,
        models=models,
    )
    bank.draw(spec.bootstrap, seed=0)
    return bank


def check_eval_set(spec: EnsembleSpec, refs: list[MemberRef], data: str) -> None:
    """Before any scoring: each backbone's store in ``data`` comes from the members' weights."""
    own, other = read_scenarios(spec.data), read_scenarios(data)
    for backbone in sorted({r.backbone for r in refs}):
        theirs = EmbeddingStore(store_path(other, backbone, spec.store_root)).manifest
        ours = EmbeddingStore(store_path(own, backbone, spec.store_root)).manifest
        if theirs["weights_hash"] != ours["weights_hash"]:
            raise DataError(
                f"{data}: the {backbone} store was embedded with weights "
                f"{theirs['weights_hash']}, the "
                f"members were trained on {ours['weights_hash']}; re-embed it with the same weights"
            )


def score_eval_set(
    spec: EnsembleSpec, refs: list[MemberRef], bank: Bank, data: str, cache_dir, log=print
) -> Bank:
    """The members on a score-only dataset: its every segment becomes ``test``; ``val`` stays the
    pools' own, so learned weights, roles and selections are fitted where they always were.

    Each backbone's store there must come from the same weights as the one the members trained on.
    """
    own = bank.datamodule
    modules: dict[str, SafetyDataModule] = {}
    parts = []
    for ref in refs:
        model = bank.models[ref.key]
        backbone = model.hparams.backbone
        if backbone not in modules:
            dm = spec.datamodule(
                [backbone], data=data, batch_size=512, score_only=True, ood_towns=[]
            )
            dm.setup()
            modules[backbone] = dm
        dm = modules[backbone]
        context = f"{dm.dataset_hash}|score-only|{ref.run_id}"
        parts.append(cached_outputs(model, dm.loader("test"), ref.key, context, cache_dir))
    dm = next(iter(modules.values()))
    names = [n for n in available(own.scenarios) if n in available(dm.scenarios)]
    for name in names:
        parts.append(
            baseline_outputs(own, ["test"], score_on=dm, cache_dir=cache_dir, name=name)["test"]
        )
    test = Outputs.stack(parts)
    log(f"[ensembles] scored {len(refs)} members and the baselines {names} on {data}", flush=True)
    keys = [r.key for r in refs] + names
    scenarios = {
        "val": bank.scenarios["val"],
        "test": dm.segments.scenario.to_numpy()[test.segment.numpy()],
    }
    out = Bank(
        {"val": bank.splits["val"], "test": test},
        {k: i for i, k in enumerate(keys)},
        scenarios,
        datamodule=own,
        bounds=bank.bounds,
        models=bank.models,
    )
    out.draw(spec.bootstrap, seed=0)
    return out


def mean_std(values: list[float]) -> tuple[float, float]:
    v = np.asarray(values, float)
    return float(v.mean()), float(v.std()) if len(v) > 1 else 0.0


def fit_aggregators(spec: EnsembleSpec, cells: list[tuple[str, Outputs]]) -> list:
    """An aggregator per (rule, validation outputs), fitted on validation only; the weighted
    averages all together (``WeightedAverage.fit_all``), as one fit costs what all of them do.
    """
    made = [
        create_aggregator(name, **(spec.weights if name == "weighted" else {})) for name, _ in cells
    ]
    weighted = [i for i, agg in enumerate(made) if isinstance(agg, WeightedAverage)]
    if weighted:
        WeightedAverage.fit_all([made[i] for i in weighted], [cells[i][1] for i in weighted])
    for i, (agg, (_, val)) in enumerate(zip(made, cells, strict=True)):
        if i not in weighted:
            agg.fit(val)
    return made


def table1(
    spec: EnsembleSpec,
    pools: dict[str, list[MemberRef]],
    bank: Bank,
    split: str = "test",
    fitted: dict | None = None,
) -> list[dict]:
    """Every ensemble row with its clustered intervals and paired Δs, then the member rows.

    ``fitted``, if given, collects each row's ensemble: {alias: (refs, aggregator, scores)}.
    """
    rows = []
    backbone_combos = [(b,) for b in spec.backbones] + (
        [tuple(spec.backbones)] if len(spec.backbones) > 1 else []
    )
    rs = bank.resamples.get(split)
    decisions = {}  # (aggregation, methods, backbones) -> test action decisions, for paired claims
    grid = [
        (agg_name, methods, backbones)
        for agg_name in spec.aggregations
        for methods in spec.combos()
        for backbones in backbone_combos
    ]
    chosen = {
        cell: [r for m in cell[1] for b in cell[2] for r in pools[registered_name(m, b)]]
        for cell in grid
    }
    picked: dict[tuple, tuple[Outputs, Outputs]] = {}  # each member set once, for every rule
    outputs = {}  # cell -> (test outputs, val outputs)
    for cell, refs in chosen.items():
        keys = tuple(r.key for r in refs)
        if keys not in picked:
            picked[keys] = bank.pick(split, refs), bank.pick("val", refs)
        outputs[cell] = picked[keys]
    aggregators = fit_aggregators(spec, [(cell[0], outputs[cell][1]) for cell in grid])
    decided = [agg.decide(outputs[cell][0]) for cell, agg in zip(grid, aggregators, strict=True)]
    # every row's resampled counts from one product per kind; its paired Δs below reuse them
    resampled = (
        [{} for _ in grid] if rs is None else drawn_decisions(rs, decided, bank.splits[split])
    )
    for i, ((agg_name, methods, backbones), agg) in enumerate(zip(grid, aggregators, strict=True)):
        label = aggregator_title(agg_name)
        refs = chosen[(agg_name, methods, backbones)]
        test_out, val_out = outputs[(agg_name, methods, backbones)]
        scores = ensemble_scores(agg, test_out, rs, val_out, bank.bounds, decided[i], resampled[i])
        key = (agg_name, "-".join(m.upper() for m in methods), "+".join(backbones))
        decisions[key] = resampled[i].get("action", decided[i].action[:, :-1].numpy())
        scores["val_action_bal"] = balanced_accuracy(
            agg.decide(val_out).action[:, :-1].numpy(), labels(val_out, "action").numpy()
        )
        if fitted is not None:
            summary = {
                "val_action_bal": scores["val_action_bal"],
                f"{split}_action_bal": scores["action_bal"],
            }
            fitted[row_alias(agg_name, methods, backbones)] = (refs, agg, summary)
        rows.append(
            {
                "group": label,
                "aggregation": agg_name,
                "methods": "-".join(m.upper() for m in methods),
                "backbones": "+".join(backbones),
                "backbone_set": list(backbones),
                "members": len(refs),
                **scores,
                **({"weights": agg.learned.tolist()} if agg_name == "weighted" else {}),
            }
        )
    if rs is not None:  # multi-backbone rows, paired with every single-backbone row of their kind
        safe = labels(bank.splits[split], "action").numpy()
        for row in rows:
            if len(row["backbone_set"]) > 1:
                row["paired"] = {
                    k[2]: paired_balanced(
                        rs,
                        decisions[(row["aggregation"], row["methods"], row["backbones"])],
                        d,
                        safe,
                    ).as_dict()
                    for k, d in decisions.items()
                    if k[:2] == (row["aggregation"], row["methods"]) and "+" not in k[2]
                }
    rows += [
        member_row(refs, bank, split)
        for label, refs in pools.items()
        if not label.startswith("reference:")
    ]
    return rows


def member_row(refs: list[MemberRef], bank: Bank, split: str) -> dict:
    """Mean ± std over a pool's members, as the paper's member and large-model rows."""
    s = member_scores(bank.pick(split, refs), bank.bounds, bank.resamples.get(split))
    head = refs[0].head
    group = "Member models" if head == "member" else f"Large single models ({head})"
    row = {
        "group": group,
        "aggregation": "member",
        "methods": refs[0].method.upper(),
        "backbones": refs[0].backbone,
        "members": len(refs),
    }
    # members that collapsed to one answer, for actions or states: counted, not averaged
    collapsed = np.zeros(len(refs), bool)
    for kind in ("action", "state"):
        flags = s.pop(f"{kind}_one_class", [])
        if len(flags) == len(refs):  # states: CBF members only
            row[f"{kind}_one_class"] = int(sum(flags))
            collapsed |= np.asarray(flags, bool)
    row["one_class"] = int(collapsed.sum())
    for key, values in s.items():
        values = [v for v in values if v == v]
        if values:
            row[key], row[f"{key}_std"] = mean_std(values)
    return row


def table2(spec: EnsembleSpec, pools, bank: Bank) -> list[dict]:
    backbone = spec.table2.get("backbone", spec.backbones[0])
    rows = []
    for method in spec.table2.get("methods", [m for m in ("sablas", "idbf") if m in spec.methods]):
        refs = pools[registered_name(method, backbone)]
        for split, name in (("test", "IND"), ("ood_test", "OOD")):
            if split not in bank.splits:
                continue
            row = {"method": method.upper(), "test_set": name, "backbone": backbone}
            for agg_name in ("majority", "uniform"):
                s = ensemble_scores(
                    fit_aggregators(spec, [(agg_name, bank.pick("val", refs))])[0],
                    bank.pick(split, refs),
                    bank.resamples[split],
                )
                row[f"{agg_name}_action_eir_test"] = s.get("action_eir_test")
                row[f"{agg_name}_state_eir"] = s.get("state_eir")
                row[f"{agg_name}_action_eir"] = s["action_eir"]
            rows.append(row)
    return rows


def consensus(spec: EnsembleSpec, pools, picks, bank: Bank, split: str = "test") -> list[dict]:
    m3 = [
        r
        for label, refs in pools.items()
        if not label.startswith("reference:")
        for r in refs
        if r.head == "member"
    ]
    rows = []
    for setting, roles in picks.items():
        results = []
        for m1, m2 in itertools.product(roles["m1"], roles["m2"]):
            agg = create_aggregator("consensus", m1=m1.key, m2=m2.key, m3=[r.key for r in m3])
            keys = list(dict.fromkeys([m1, m2, *m3]))
            results.append(ensemble_scores(agg, bank.pick(split, keys), bank.resamples[split]))
        row = {"setting": setting, "combinations": len(results)}
        for key in ("action_safe", "action_unsafe", "m3_calls"):
            row[key], row[f"{key}_std"] = mean_std([r[key] for r in results])
        row["m3_calls_ci"] = [
            float(np.mean([r["m3_calls_ci"][i] for r in results])) for i in (0, 1)
        ]
        rows.append(row)
    return rows

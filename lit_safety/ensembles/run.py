"""``lit-safety ensembles --spec FILE``: resolve, score, tabulate, and log one MLflow run."""

from __future__ import annotations

import time
from pathlib import Path

from lit_safety.data.scenarios import shared_reads
from lit_safety.ensembles.artifact import FittedEnsemble
from lit_safety.ensembles.build import (
    check_eval_set,
    consensus,
    score_eval_set,
    score_members,
    table1,
    table2,
)
from lit_safety.ensembles.claims import (
    consensus_claims,
    eir_claims,
    ensemble_claims,
    multi_backbone_claims,
    vision_rows,
)
from lit_safety.ensembles.registered import ensemble_name, register_ensemble
from lit_safety.ensembles.report import write_report
from lit_safety.ensembles.spec import listed_members, load_spec
from lit_safety.members import experiment_id, provenance


def all_claims(t1, t2, cons, bank, pools) -> tuple[list[dict], list[dict]]:
    vision, vision_claims = vision_rows(bank, pools)
    found = [
        *vision_claims,
        *ensemble_claims(t1),
        *multi_backbone_claims(t1),
        *eir_claims(t2),
        *consensus_claims(cons),
    ]
    return vision, found


def sizes_of(bank) -> dict:
    return {
        s: {"segments": int(out.action.shape[1]), "scenarios": len(bank.resamples[s].names)}
        for s, out in bank.splits.items()
    }


def register_all(spec, fitted: dict, bank, run_id: str, log=print) -> dict[str, str]:
    """Every Table 1 ensemble as a version of ``ensemble-<spec>`` under its row's alias, from the
    members the bank already loaded.
    """
    name, versions, new = ensemble_name(spec.name), {}, 0
    t0 = time.perf_counter()
    for alias, (refs, agg, scores) in fitted.items():
        ensemble = FittedEnsemble(
            agg,
            [bank.models[r.key] for r in refs],
            [{"name": r.name, "version": r.version} for r in refs],
            bounds=bank.bounds,
            info={"spec": spec.name, **scores},
        )
        versions[alias], made = register_ensemble(ensemble, name, alias, run_id)
        new += made
    log(
        f"[ensembles] registered {len(versions)} ensembles as "
        f"{name}@<aggregation>-<methods>-<backbones> "
        f"({new} new versions, {time.perf_counter() - t0:.1f} s)",
        flush=True,
    )
    return versions


def build_ensembles(path: str, log=print, eval_data: list[str] = ()) -> Path:
    """Build and score every ensemble of a spec; ``eval_data``: score-only datasets, one report
    section (folder ``eval-<name>``) each, with fitting kept on the pools' own validation split.
    Each dataset is read once, however many backbones' datamodules read it (``shared_reads``).
    A dry run, which only lists the members, is ``ensembles.spec.dry_run``.
    """
    with shared_reads():
        return _build_ensembles(path, log, eval_data)


def _build_ensembles(path: str, log, eval_data) -> Path:
    """One function (70 lines): the build's steps in order, under the one MLflow run they log to."""
    spec = load_spec(path)
    pools, picks, refs = listed_members(spec, log)
    for data in eval_data:
        check_eval_set(spec, refs, data)
    folder = Path(spec.reports) / spec.name
    t0 = time.perf_counter()
    bank = score_members(spec, refs, folder / "cache", log=log)
    t1_start = time.perf_counter()
    fitted: dict = {}
    t1 = table1(spec, pools, bank, fitted=fitted)
    t2 = table2(spec, pools, bank) if "ood_test" in bank.splits else []
    cons = consensus(spec, pools, picks, bank) if picks else []
    vision, found = all_claims(t1, t2, cons, bank, pools)
    aggregation_s = time.perf_counter() - t1_start
    members = {label: [r.key for r in rs] for label, rs in pools.items()}
    files = write_report(folder, t1, t2, cons, found, members, vision=vision, sizes=sizes_of(bank))
    for data in eval_data:
        extra = score_eval_set(spec, refs, bank, data, folder / "cache", log=log)
        e1 = table1(spec, pools, extra)
        e_cons = consensus(spec, pools, picks, extra) if picks else []
        e_vision, e_found = all_claims(e1, [], e_cons, extra, pools)
        sub = folder / f"eval-{Path(data).name}"
        files += write_report(
            sub, e1, [], e_cons, e_found, members, vision=e_vision, sizes=sizes_of(extra)
        )
        log(f"[ensembles] score-only set {data}: report in {sub}/", flush=True)
    log(
        f"[ensembles] member passes {t1_start - t0:.1f} s, {len(t1)} Table 1 rows and the rest "
        f"{aggregation_s:.2f} s"
    )
    import mlflow

    with mlflow.start_run(experiment_id=experiment_id("ensembles"), run_name=spec.name):
        mlflow.log_params(
            {"spec": spec.source, "pool": spec.pool, "members": len(refs), **provenance()}
        )
        mlflow.log_params(
            {
                f"members.{label}"[:250]: ",".join(f"v{r.version}" for r in rs)
                for label, rs in pools.items()
            }
        )
        for f in files:
            if f.is_file():
                mlflow.log_artifact(str(f))
        for i, c_ in enumerate(found, start=1):
            mlflow.set_tag(f"claim.{i}", f"{c_['verdict']}: {c_['claim']}"[:5000])
        if spec.register:
            register_all(spec, fitted, bank, mlflow.active_run().info.run_id, log)
    log(f"[ensembles] report in {folder}/ (table1.md, table2.md, consensus.md, claims.md, plots)")
    return folder

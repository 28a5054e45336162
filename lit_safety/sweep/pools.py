"""A study's pool in the registry: the best trials registered once each, with rank aliases."""

from __future__ import annotations

import optuna
import pandas as pd
from mlflow.exceptions import MlflowException
from optuna.trial import TrialState

from lit_safety.members import client, create_version, pool_alias, pool_versions, registered_name
from lit_safety.sweep.spec import Pair, SweepSpec
from lit_safety.sweep.storage import OVER_BUDGET, best_value, open_storage, retry


def _delete_version(c, name: str, version) -> None:
    """Delete a duplicate version; the other worker that saw it may have deleted it first."""
    gone = lambda e: isinstance(e, MlflowException) and e.error_code == "RESOURCE_DOES_NOT_EXIST"  # noqa: E731
    retry(c.delete_model_version, name, version, done_if=gone)


def register_pool(spec: SweepSpec, pair: Pair, study) -> list[tuple[str, int]]:
    """Register the best ``pool_size`` trials (once each) and point the pool's aliases at them."""
    c = client()
    name = registered_name(pair.method, pair.backbone, pair.head)
    complete = [
        t
        for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        if "run_id" in t.user_attrs
    ]
    best = sorted(complete, key=lambda t: (-t.value, t.number))[: spec.pool_size]
    pool_tag = f"pool.{spec.name}"

    def versions():
        if not c.search_registered_models(f"name = '{name}'", max_results=1):
            return []
        return c.search_model_versions(f"name = '{name}'")

    chosen = []
    for rank, t in enumerate(best, start=1):
        # the run id too: a study started afresh numbers its trials from 0 again, and its
        # members must not be mistaken for the old study's
        key = f"{study.study_name}#{t.number}@{t.user_attrs['run_id']}"
        same = sorted(
            (mv for mv in versions() if mv.tags.get("trial_key") == key),
            key=lambda mv: int(mv.version),
        )
        if not same:
            tags = {**t.user_attrs["member_tags"], "trial_key": key, "sweep": spec.name}
            retry(create_version, t.user_attrs["run_id"], name, tags)
            same = sorted(
                (mv for mv in versions() if mv.tags.get("trial_key") == key),
                key=lambda mv: int(mv.version),
            )
        for extra in same[1:]:  # another worker registered it at the same moment: keep the first
            _delete_version(c, name, extra.version)
        version = str(same[0].version)
        retry(c.set_model_version_tag, name, version, pool_tag, str(rank))
        retry(c.set_registered_model_alias, name, pool_alias(spec.name, rank), version)
        chosen.append((version, t.number))
    keep = {v for v, _ in chosen}
    for mv in versions():
        if pool_tag in mv.tags and str(mv.version) not in keep:
            retry(c.delete_model_version_tag, name, mv.version, pool_tag)
    return chosen


def sweep_status(spec: SweepSpec):
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = open_storage(spec.storage_url)
    names = {s.study_name for s in optuna.get_all_study_summaries(storage)}
    c = client()
    rows = []
    for pair in spec.pairs:
        row = {
            "pair": pair.label,
            "complete": 0,
            "pruned": 0,
            "failed": 0,
            "running": 0,
            "best": None,
            "pool": "",
        }
        if spec.study_name(pair) in names:
            study = optuna.load_study(study_name=spec.study_name(pair), storage=storage)
            for t in study.get_trials(deepcopy=False):
                key = {
                    "COMPLETE": "complete",
                    "PRUNED": "pruned",
                    "FAIL": "failed",
                    "RUNNING": "running",
                }.get(t.state.name)
                if key and not t.user_attrs.get(OVER_BUDGET):  # past the budget: not a trial of it
                    row[key] += 1
            row["best"] = best_value(study)
        name = registered_name(pair.method, pair.backbone, pair.head)
        if c.search_registered_models(f"name = '{name}'", max_results=1):
            aliases = c.get_registered_model(name).aliases
            pool = pool_versions(aliases, spec.name)
            row["pool"] = " ".join(f"v{v}" for _, v in pool)
        rows.append(row)
    return pd.DataFrame(rows)

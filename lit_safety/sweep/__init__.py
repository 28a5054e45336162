"""Optuna sweeps that grow a pool of members per (method, backbone[, head]).

    lit-safety sweep run sweeps/demo.yaml        # run (or resume) every pair's study
    lit-safety sweep status sweeps/demo.yaml     # trials, best value and pool per pair

One study per pair, in ``storage`` (default: SQLite at ``sweeps/<name>.db``; any RDB URL such as
``postgresql://…`` lets workers on several machines share the studies; ``journal:PATH`` uses an
Optuna journal file). Each trial trains one member with its own seed and sampled
hyper-parameters, as an MLflow run nested under the study's parent run. When a study has its
trials, the best ``pool_size`` become the pool: registered versions tagged ``pool=<name>`` with
aliases ``<name>-1`` … ``<name>-k``. Re-running resumes: finished trials are kept, a trial
killed mid-way is marked FAIL and not counted, and registration is idempotent.

The trial loop (``run_sweep``, ``run_pair``, ``OptunaPruning``) loads with its first use: it
imports Lightning and torch, which ``sweep status`` and a spec's checks do without.
"""

from lit_safety.sweep.pools import _delete_version, register_pool, sweep_status
from lit_safety.sweep.spec import Pair, SweepError, SweepSpec, load_spec, sample_hparams
from lit_safety.sweep.storage import (
    OVER_BUDGET,
    counted,
    create_study,
    end_orphan_runs,
    open_storage,
    over_budget,
)

__all__ = [
    "OVER_BUDGET",
    "OptunaPruning",
    "Pair",
    "SweepError",
    "SweepSpec",
    "_delete_version",
    "counted",
    "create_study",
    "end_orphan_runs",
    "load_spec",
    "open_storage",
    "over_budget",
    "register_pool",
    "run_pair",
    "run_sweep",
    "sample_hparams",
    "sweep_status",
]

TRIAL_LOOP = ("OptunaPruning", "run_pair", "run_sweep")


def __getattr__(name: str):
    if name in TRIAL_LOOP:
        import lit_safety.sweep.run as trial_loop

        return getattr(trial_loop, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

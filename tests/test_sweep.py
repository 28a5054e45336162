import os
import signal
import subprocess
import sys
import time

import optuna
import pytest
import yaml
from optuna.trial import TrialState

from lit_safety.data.embedding import embed
from lit_safety.data.scenarios import read_scenarios
from lit_safety.members import client
from lit_safety.sweep import SweepError, load_spec, run_sweep, sweep_status
from tests.conftest import TinyBackbone, mlflow_serving


@pytest.fixture
def sweep_data(fake_root):
    root, _ = fake_root
    s = read_scenarios(root)
    for name in ("tiny", "tiny2"):
        embed(s, TinyBackbone(name), progress=False, workers=0)
    return root


def write_spec(tmp_path, root, **over):
    spec = {
        "name": "t",
        "data": str(root),
        "storage": f"sqlite:///{tmp_path / 'sweeps' / 't.db'}",
        "trials": 3,
        "pool_size": 2,
        "max_epochs": 1,
        "batch_size": 8,
        "pruning": False,
        "pairs": [{"method": "dh", "backbone": "tiny"}, {"method": "idbf", "backbone": "tiny2"}],
        "search": {
            "lr": {"low": 1e-4, "high": 1e-2, "log": True},
            "gamma_neg": {"low": 2.0, "high": 6.0},
        },
    }
    spec.update(over)
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def versions(name):
    return client().search_model_versions(f"name = '{name}'")


def test_tiny_sweep_registers_exactly_the_pools(sweep_data, tracking, tmp_path, capsys):
    from lit_safety.commands import run_sweep_status

    path = write_spec(tmp_path, sweep_data)
    spec = load_spec(path)
    run_sweep(spec, log=lambda *a, **k: None)
    for name in ("dh-tiny", "idbf-tiny2"):
        vs = versions(name)
        assert len(vs) == 2
        aliases = client().get_registered_model(name).aliases
        assert set(aliases) == {"t-1", "t-2"}
        assert {v.tags["pool.t"] for v in vs} == {"1", "2"}
        assert len({v.tags["trial_key"] for v in vs}) == 2
    status = sweep_status(spec)
    assert status.complete.tolist() == [3, 3] and all(p.count("v") == 2 for p in status.pool)
    for pair in spec.pairs:  # each study's parent run ended with its budget
        study = optuna.load_study(study_name=spec.study_name(pair), storage=spec.storage_url)
        parent = study.user_attrs["mlflow_parent_run"]
        assert client().get_run(parent).info.status == "FINISHED"
        logged = yaml.safe_load(
            open(client().download_artifacts(parent, "sweep.yaml", str(tmp_path)))
        )
        assert logged["trials"] == spec.trials and logged["val_fraction"] == 0.2  # defaults too
    run_sweep(spec, log=lambda *a, **k: None)  # a re-run trains nothing and registers nothing new
    assert len(versions("dh-tiny")) == 2
    assert sweep_status(spec).complete.tolist() == [3, 3]
    # the sampled hyper-parameters differ per trial, and only those the method takes are sampled
    study = optuna.load_study(study_name="t:dh-tiny", storage=spec.storage_url)
    assert len({t.params["lr"] for t in study.trials}) == 3
    assert (
        "gamma_neg"
        not in optuna.load_study(study_name="t:idbf-tiny2", storage=spec.storage_url)
        .trials[0]
        .params
    )
    # a replicate (`sweep run FILE --seed 7`): its own studies and pool, other trials and seeds,
    # and the original pool untouched
    rep = spec.replicate(7)
    assert (rep.name, rep.seed, spec.name, spec.seed) == ("t-s7", 7, "t", 0)
    run_sweep(rep, log=lambda *a, **k: None)
    assert set(client().get_registered_model("dh-tiny").aliases) == {
        "t-1",
        "t-2",
        "t-s7-1",
        "t-s7-2",
    }
    rep_study = optuna.load_study(study_name="t-s7:dh-tiny", storage=rep.storage_url)
    assert not {t.params["lr"] for t in rep_study.trials} & {t.params["lr"] for t in study.trials}
    seeds = {int(v.tags["seed"]): v.version for v in versions("dh-tiny")}
    assert len(seeds) == 4 and sum(7000 <= k < 7003 for k in seeds) == 2
    path = write_spec(tmp_path, sweep_data)  # the logged copy downloaded above overwrote it
    run_sweep_status(str(path), seed=7)  # `lit-safety sweep status FILE --seed 7`
    out = capsys.readouterr().out
    mine = sorted(f"v{v}" for k, v in seeds.items() if k >= 7000)
    assert out.startswith("sweep t-s7:") and all(v in out.splitlines()[-2] for v in mine)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"learning_rate": 1}, "unknown key"),
        ({"search": {"lr": {"low": 1e-2, "high": 1e-3}}}, "low < high"),
        ({"search": {"lr": {"low": 0, "high": 1e-3, "log": True}}}, "log-scaled"),
        ({"pairs": [{"method": "cbf", "backbone": "tiny"}]}, "unknown method"),
        ({"search": {"momentum": {"low": 0.1, "high": 0.9}}}, "unknown hyper-parameter"),
        ({"trials": 1}, "at least pool_size"),
        ({"fixed_by_method": {"dh": 0.97}}, "expected {method: {hyper-parameter: value}}"),
        ({"fixed_by_method": {"sablas": {"ema": 0.9}}}, "no pair trains 'sablas'"),
        ({"fixed_by_method": {"dh": {"dynamics_weight": 2}}}, "that dh does not take"),
    ],
)
def test_bad_sweep_files_fail_before_training(sweep_data, tmp_path, change, message):
    with pytest.raises(SweepError, match=message):
        load_spec(write_spec(tmp_path, sweep_data, **change))


def test_a_method_s_own_fixed_settings_override_the_shared_ones(sweep_data, tmp_path):
    from lit_safety.sweep.spec import sample_hparams

    spec = load_spec(
        write_spec(
            tmp_path,
            sweep_data,
            fixed={"ema": 0.5, "latent": 8},
            fixed_by_method={"dh": {"ema": 0.97, "gamma_neg": 5.0}},
        )
    )
    trial = optuna.trial.FixedTrial({"lr": 1e-3, "gamma_neg": 3.0})
    dh, idbf = (sample_hparams(trial, spec, pair) for pair in spec.pairs)
    # dh's own entry wins over the shared fixed value and over the search
    assert (dh["ema"], dh["gamma_neg"], dh["latent"], dh["lr"]) == (0.97, 5.0, 8, 1e-3)
    assert (idbf["ema"], idbf["latent"], idbf["lr"]) == (0.5, 8, 1e-3)


def test_objective_a_method_does_not_log_fails_before_training(sweep_data, tracking, tmp_path):
    spec = load_spec(write_spec(tmp_path, sweep_data, objective="val/state_bal_acc"))
    with pytest.raises(SweepError, match="not logged by dh"):
        run_sweep(spec)
    assert not (tmp_path / "sweeps" / "t.db").exists()


def sweep_process(path, tracking_uri, *extra):
    env = {**os.environ, "MLFLOW_TRACKING_URI": tracking_uri, "HF_HUB_OFFLINE": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "lit_safety.cli", "sweep", "run", str(path), *extra],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def trial_states(storage, study):
    if storage.startswith("sqlite:///") and not os.path.exists(storage.removeprefix("sqlite:///")):
        return []
    try:
        trials = optuna.load_study(study_name=study, storage=storage).get_trials(deepcopy=False)
    except (KeyError, Exception):  # not created yet, or tables still being made
        return []
    return [t.state for t in trials]


@pytest.mark.slow  # 25 s: a subprocess sweep killed and resumed; `make test-all` runs it
def test_killed_sweep_resumes_without_double_counting(sweep_data, tracking, tmp_path):
    path = write_spec(
        tmp_path,
        sweep_data,
        trials=5,
        max_epochs=6,
        pairs=[{"method": "sablas", "backbone": "tiny"}],
    )
    spec = load_spec(path)
    proc = sweep_process(path, tracking)
    deadline = time.time() + 120
    while time.time() < deadline:
        states = trial_states(spec.storage_url, "t:sablas-tiny")
        if states.count(TrialState.COMPLETE) >= 2 and TrialState.RUNNING in states:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert trial_states(spec.storage_url, "t:sablas-tiny").count(TrialState.COMPLETE) < 5
    again = sweep_process(path, tracking)
    out, _ = again.communicate(timeout=300)
    assert again.returncode == 0, out
    states = trial_states(spec.storage_url, "t:sablas-tiny")
    assert states.count(TrialState.COMPLETE) == 5
    assert TrialState.RUNNING not in states and states.count(TrialState.FAIL) <= 1
    vs = versions("sablas-tiny")
    assert len(vs) == 2 and len({v.tags["trial_key"] for v in vs}) == 2


def two_workers(path, tracking_uri, study):
    spec = load_spec(path)
    procs = [sweep_process(path, tracking_uri) for _ in range(2)]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    for o in outs:
        print(o[-4000:])
    assert all(p.returncode == 0 for p in procs)
    states = trial_states(spec.storage_url, study)
    # the budget holds exactly with two workers
    assert states.count(TrialState.COMPLETE) == spec.trials
    assert len(versions("dh-tiny")) == 2  # and nothing is registered outside the pool
    assert TrialState.FAIL not in states
    vs = versions("dh-tiny")
    assert len(vs) == 2 and len({v.tags["trial_key"] for v in vs}) == 2
    assert set(client().get_registered_model("dh-tiny").aliases) == {"t-1", "t-2"}


POSTGRES = os.environ.get("LIT_SAFETY_TEST_POSTGRES")
# The tests that spawn sweep processes run one after another on one test worker: two of them at
# once put 4 sweep processes beside the other test worker on 2 cores, which took 98 s, not 20
SPAWNS = pytest.mark.xdist_group("spawned-sweep-processes")


@pytest.mark.skipif(
    bool(POSTGRES),
    reason="the same two workers run on PostgreSQL and a tracking server here (the test below); "
    "make test keeps its 3 minutes by running one of the two",
)
@SPAWNS
def test_two_workers_share_one_sqlite_study(sweep_data, fresh_tracking, tmp_path):
    """Two sweep processes on one SQLite study (the default storage), where no PostgreSQL runs;
    one sqlite file written by two processes is also what the whole-pairs test does. The MLflow
    store does not exist yet: both processes make its schema at once."""
    path = write_spec(tmp_path, sweep_data, trials=4, pairs=[{"method": "dh", "backbone": "tiny"}])
    two_workers(path, fresh_tracking, "t:dh-tiny")


def mlflow_server(folder, backend: str | None = None):
    """An MLflow tracking server on 127.0.0.1 that stores and serves the artifacts itself, as
    machines that share nothing but the network would use it (runs in ``backend``, a database
    URL; SQLite by default)."""
    backend = backend or f"sqlite:///{folder / 'server.db'}"
    return mlflow_serving(
        "server",
        "--backend-store-uri",
        backend,
        "--artifacts-destination",
        str(folder / "server-artifacts"),
        "--serve-artifacts",
        ready="/health",
        env={"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
    )


@pytest.mark.skipif(
    not POSTGRES,
    reason="no PostgreSQL server: .ci/run starts one and sets LIT_SAFETY_TEST_POSTGRES",
)
@SPAWNS
def test_two_workers_share_one_postgres_study_through_a_tracking_server(
    sweep_data, tracking, tmp_path, monkeypatch
):
    """Several machines' set-up: one PostgreSQL database for the Optuna studies and the MLflow
    server's runs, artifacts uploaded through the server, one set of pools."""
    import sqlalchemy

    from lit_safety.members import load_member

    engine = sqlalchemy.create_engine(POSTGRES)
    with engine.begin() as conn:  # a clean database: Optuna's tables and, apart, MLflow's
        conn.execute(sqlalchemy.text("DROP SCHEMA public CASCADE; CREATE SCHEMA public;"))
        conn.execute(sqlalchemy.text("DROP SCHEMA IF EXISTS mlflow CASCADE; CREATE SCHEMA mlflow;"))
    # both keep an alembic_version table, so the server's runs live in their own schema
    runs_db = POSTGRES + ("&" if "?" in POSTGRES else "?") + "options=-csearch_path%3Dmlflow"
    path = write_spec(
        tmp_path,
        sweep_data,
        trials=4,
        storage=POSTGRES,
        pairs=[{"method": "dh", "backbone": "tiny"}],
    )
    with mlflow_server(tmp_path, runs_db) as server:
        monkeypatch.setenv("MLFLOW_TRACKING_URI", server)
        two_workers(path, server, "t:dh-tiny")
        with engine.begin() as conn:  # the runs are in PostgreSQL, not in a file beside it
            runs = conn.execute(sqlalchemy.text("SELECT count(*) FROM mlflow.runs")).scalar()
        assert runs >= 4 and not (tmp_path / "server.db").exists()
        # the pool's files went up through the server: its members load from it by alias
        model, mv = load_member("dh-tiny", alias="t-1")
        assert mv.source.startswith("mlflow-artifacts:") and type(model).__name__ == "DH"
    assert (tmp_path / "server-artifacts").is_dir()


@pytest.mark.parametrize("name", ["demo", "paper", "paper-large", "paper-ood"])
def test_shipped_sweep_files_are_valid(name):
    from pathlib import Path

    spec = load_spec(Path(__file__).parent.parent / "sweeps" / f"{name}.yaml")
    assert spec.pool_size == 5 and spec.trials >= 5
    if name == "paper":
        assert {p.label for p in spec.pairs} == {
            f"{m}-{b}" for m in ("idbf", "sablas", "dh") for b in ("clip-vit-b32", "vc1-vitb")
        }
    if name == "paper-large":
        assert {p.head for p in spec.pairs} == {"deeper", "wider"}


def test_pruning_callback_reports_and_prunes():
    from types import SimpleNamespace

    import torch

    from lit_safety.sweep import OptunaPruning

    study = optuna.create_study(
        direction="maximize", pruner=optuna.pruners.ThresholdPruner(lower=0.6)
    )
    trial = study.ask()
    cb = OptunaPruning(trial, "val/bal_acc")
    good = SimpleNamespace(
        callback_metrics={"val/bal_acc": torch.tensor(0.7)},
        sanity_checking=False,
        current_epoch=0,
        logger=None,
    )
    cb.on_validation_end(good, None)  # above the threshold: goes on
    bad = SimpleNamespace(
        callback_metrics={"val/bal_acc": torch.tensor(0.5)},
        sanity_checking=False,
        current_epoch=1,
        logger=SimpleNamespace(run_id="r1"),
    )
    with pytest.raises(optuna.TrialPruned):
        cb.on_validation_end(bad, None)
    assert cb.run_id == "r1"
    assert study.trials[0].intermediate_values == {0: pytest.approx(0.7), 1: pytest.approx(0.5)}


def test_runs_of_trials_that_no_longer_run_end_failed(sweep_data, tracking, tmp_path):
    from lit_safety.members import experiment_id
    from lit_safety.sweep import create_study, end_orphan_runs

    spec = load_spec(write_spec(tmp_path, sweep_data, pairs=[{"method": "dh", "backbone": "tiny"}]))
    study = create_study(spec, spec.pairs[0])
    c, exp = client(), experiment_id(spec.experiment_name)
    runs = {}
    for state in ("killed", "running"):
        trial = study.ask()
        tags = {"optuna.study": study.study_name, "optuna.trial": str(trial.number)}
        runs[state] = c.create_run(exp, tags=tags).info.run_id
        if state == "killed":  # its worker died: the trial is failed, its run was left RUNNING
            study.tell(trial, state=TrialState.FAIL)
    assert end_orphan_runs(spec, study) == 1
    assert c.get_run(runs["killed"]).info.status == "FAILED"
    assert c.get_run(runs["running"]).info.status == "RUNNING"  # a live trial's run is left alone


def test_a_duplicate_version_deleted_by_the_other_worker_first_is_not_an_error(tracking):
    import mlflow

    from lit_safety.sweep import _delete_version

    c = client()
    c.create_registered_model("dup")
    with mlflow.start_run() as run:
        pass
    v = c.create_model_version("dup", f"runs:/{run.info.run_id}/m", run.info.run_id)
    _delete_version(c, "dup", v.version)  # this worker deletes it
    _delete_version(c, "dup", v.version)  # the other worker, a moment later: nothing to do
    assert c.search_model_versions("name = 'dup'") == []


def test_a_schema_race_on_a_server_database_is_retried(monkeypatch):
    """Two hosts create the first schema at once: the loser's CREATE fails, its retry finds it."""
    import sqlalchemy

    from lit_safety.sweep import storage

    calls = []

    def flaky(url, **kw):
        calls.append(url)
        if len(calls) == 1:
            raise sqlalchemy.exc.IntegrityError("CREATE TYPE studydirection", {}, Exception("dup"))
        return "storage"

    monkeypatch.setattr(storage.optuna.storages, "RDBStorage", flaky)
    monkeypatch.setattr(storage.time, "sleep", lambda s: None)
    assert storage.open_storage("postgresql://h/db") == "storage" and len(calls) == 2
    calls.clear()
    with pytest.raises(sqlalchemy.exc.IntegrityError):  # SQLite has its lock: no retry there
        storage.open_storage("sqlite:////tmp/x.db")


@pytest.mark.slow  # 23 s: two spawned sweep processes, 10 s of imports each; `make test-all`
@SPAWNS
def test_sweep_processes_take_whole_pairs(sweep_data, tracking, tmp_path):
    spec = load_spec(write_spec(tmp_path, sweep_data, trials=2))
    run_sweep(spec, log=lambda *a, **k: None, workers=2)
    workers = {}
    for pair in spec.pairs:
        study = optuna.load_study(study_name=spec.study_name(pair), storage=spec.storage_url)
        states = [t.state for t in study.trials]
        assert states.count(TrialState.COMPLETE) == 2  # the budget, in that pair's one process
        workers[pair.label] = {t.user_attrs["worker"] for t in study.trials}
        assert len(workers[pair.label]) == 1  # its trials ran one after another: reproducible
        assert set(client().get_registered_model(pair.label).aliases) == {"t-1", "t-2"}
    assert workers["dh-tiny"] != workers["idbf-tiny2"]  # in two processes


def test_a_study_started_afresh_registers_its_own_members(sweep_data, tracking, tmp_path):
    spec = load_spec(write_spec(tmp_path, sweep_data, pairs=[{"method": "dh", "backbone": "tiny"}]))
    run_sweep(spec, log=lambda *a, **k: None)
    first = {v.version for v in versions("dh-tiny")}
    optuna.delete_study(study_name=spec.study_name(spec.pairs[0]), storage=spec.storage_url)
    run_sweep(spec, log=lambda *a, **k: None)  # trial numbers 0, 1, 2 again, new runs
    pool = set(client().get_registered_model("dh-tiny").aliases.values())
    assert pool and not pool & first  # the new study's members, not the old ones
    assert all("pool.t" not in v.tags for v in versions("dh-tiny") if v.version in first)

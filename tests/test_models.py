"""Members and ensembles as files and as MLflow models: saved, loaded, served."""

import json
import urllib.request

import numpy as np
import pytest
import torch

from lit_safety.aggregators import create_aggregator
from lit_safety.ensembles.artifact import FittedEnsemble, load_bundle
from lit_safety.filter import pyfunc
from lit_safety.methods import create_method
from tests.conftest import BOUNDS, DIMS, mlflow_serving

BOX = [BOUNDS[0].tolist(), BOUNDS[1].tolist()]
pytestmark = pytest.mark.xdist_group("mlflow-models")  # the module's model is built once


def members(n=3):
    torch.manual_seed(0)
    methods = ["idbf", "sablas", "dh"]
    return [create_method(methods[i % 3], **DIMS, control_bounds=BOX).eval() for i in range(n)]


def batch_of(example):
    return {
        "embeddings": {"syn": torch.as_tensor(example["embeddings/syn"])},
        "controls": torch.as_tensor(example["controls"]),
    }


def example(n=6):
    x = pyfunc.example_input({"syn": (2, 8)}, batch=n)
    x["u_ref"] = np.random.default_rng(1).uniform(-4, 4, (n, 2)) * [1, 0.15]
    return x


@pytest.mark.parametrize(
    "agg",
    [
        create_aggregator("weighted", weights=[0.5, 0.3, 0.2]),
        create_aggregator(
            "consensus",
            m1="a:1",
            m2="b:1",
            m3=["a:1", "b:1", "c:1"],
            unsafe_acc={"a:1": 0.4, "b:1": 0.9},
        ),
        create_aggregator("majority"),
    ],
    ids=["weighted", "consensus", "majority"],
)
def test_a_saved_ensemble_filters_as_the_one_that_was_fitted(tmp_path, agg):
    refs = [{"name": k, "version": "1"} for k in "abc"]
    fitted = FittedEnsemble(agg, members(), refs, metric="euclidean")
    back = load_bundle(fitted.save(tmp_path / "ens"))
    assert back.aggregator.params() == agg.params() and back.keys == ["a:1", "b:1", "c:1"]
    assert back.bounds == BOX  # the box the members were trained for
    x = example()
    want = fitted.safety_filter()(batch_of(x), x["u_ref"])
    got = back.safety_filter()(batch_of(x), x["u_ref"])
    np.testing.assert_allclose(got.u, want.u)
    assert got.status == want.status and np.isnan(got.barrier[2]).all()  # DH has no barrier


def test_saving_over_an_ensemble_leaves_no_half_written_folder(tmp_path):
    fitted = FittedEnsemble(
        create_aggregator("uniform"),
        members(2),
        [{"name": "a", "version": "1"}, {"name": "b", "version": "1"}],
    )
    fitted.save(tmp_path / "ens")
    fitted.save(tmp_path / "ens")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ens"]
    with pytest.raises(FileNotFoundError, match="not a saved ensemble"):
        load_bundle(tmp_path)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """An MLflow model of a 3-member weighted ensemble, and the ensemble itself."""
    tmp = tmp_path_factory.mktemp("model")
    refs = [{"name": k, "version": "1"} for k in "abc"]
    fitted = FittedEnsemble(create_aggregator("weighted", weights=[0.6, 0.3, 0.1]), members(), refs)
    folder = fitted.save(tmp / "ens")
    return pyfunc.save_model(tmp / "model", {"ensemble": str(folder)}, fitted), fitted


def test_the_mlflow_model_filters_a_batch_as_the_ensemble_does(model_dir):
    import mlflow

    path, fitted = model_dir
    x = example()
    got = mlflow.pyfunc.load_model(str(path)).predict(x)
    want = fitted.safety_filter()(batch_of(x), x["u_ref"])
    np.testing.assert_allclose(got["u"], want.u)
    assert list(got["status"]) == want.status and got["B"].shape == (6, 3)
    assert (got["intervened"] == want.intervened).all()


def test_a_registered_ensemble_is_served_by_alias_and_answers_a_post(model_dir, tracking):
    import mlflow

    from lit_safety.ensembles.registered import load_ensemble, register_ensemble
    from lit_safety.members import client, experiment_id

    _, fitted = model_dir
    client()
    with mlflow.start_run(experiment_id=experiment_id("ensembles")) as run:
        first, made = register_ensemble(fitted, "ensemble-t", "weighted-all", run.info.run_id)
        again, made_again = register_ensemble(fitted, "ensemble-t", "weighted-all", run.info.run_id)
        other = FittedEnsemble(
            create_aggregator("weighted", weights=[0.2, 0.2, 0.6]), fitted.models, fitted.refs
        )
        changed, _ = register_ensemble(other, "ensemble-t", "weighted-all", run.info.run_id)
    assert (first, made, again, made_again, changed) == ("1", True, "1", False, "2")
    from lit_safety.members import list_members

    table = list_members(kind="ensemble")
    assert list(table.version) == [1, 2] and list(table.aliases) == ["", "weighted-all"]
    assert list(table.members) == [3, 3] and list_members().empty  # members list no ensembles
    np.testing.assert_allclose(
        load_ensemble("ensemble-t", alias="weighted-all")[0].aggregator.params()["weights"],
        [0.2, 0.2, 0.6],
        rtol=1e-6,
    )
    # version 1 keeps its own files, though the same run registered version 2 under its alias
    np.testing.assert_allclose(
        load_ensemble("ensemble-t", version=1)[0].aggregator.params()["weights"],
        [0.6, 0.3, 0.1],
        rtol=1e-6,
    )
    # a fresh process, the MLflow server of the registry: served by alias on 127.0.0.1, one POST
    x = example(4)
    answer = serve_and_post("models:/ensemble-t@weighted-all", x, {"MLFLOW_TRACKING_URI": tracking})
    want = other.safety_filter()(batch_of(x), x["u_ref"])
    np.testing.assert_allclose(np.array(answer["u"]), want.u, rtol=1e-6)
    assert answer["status"] == want.status and np.array(answer["B"]).shape == (4, 3)


def serve_and_post(model_uri: str, x: dict, env: dict) -> dict:
    """``mlflow models serve`` on 127.0.0.1, then one POST of ``x``; the answer."""
    serve = ("models", "serve", "-m", model_uri, "--env-manager", "local")
    with mlflow_serving(*serve, ready="/ping", env=env) as url:
        body = json.dumps({"inputs": {k: v.tolist() for k, v in x.items()}}).encode()
        request = urllib.request.Request(
            f"{url}/invocations", body, {"Content-Type": "application/json"}
        )
        return json.loads(urllib.request.urlopen(request, timeout=30).read())["predictions"]


def test_an_ensemble_from_registry_references(tracking, tmp_path):
    import mlflow

    from lit_safety.ensembles.registered import ensemble_from_registry
    from lit_safety.filter.pyfunc import log_member_artifacts
    from lit_safety.members import client, create_version, experiment_id, save_member

    client()
    for i, model in enumerate(members(2)):  # an iDBF and a SABLAS member, each in its own run
        with mlflow.start_run(experiment_id=experiment_id("t")) as run:
            folder = save_member(model, tmp_path / str(i))
            log_member_artifacts(folder, run.info.run_id, model)
            create_version(run.info.run_id, f"m{i}", {"method": model.registered_name})
        client().set_registered_model_alias(f"m{i}", "best", "1")
    ens = ensemble_from_registry(
        ["m0@best", "m1:1"], "consensus", m1="m0:1", m2="m1:1", m3=["m0:1", "m1:1"]
    )
    assert ens.keys == ["m0:1", "m1:1"] and ens.aggregation == "consensus"
    assert [type(m).__name__ for m in ens.models] == ["IDBF", "SABLAS"]
    with pytest.raises(ValueError, match="expected name:version or name@alias"):
        ensemble_from_registry(["m0"])

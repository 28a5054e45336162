import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from lit_safety.data.embedding import embed
from lit_safety.data.scenarios import read_scenarios
from lit_safety.ensembles.registered import load_ensemble
from lit_safety.ensembles.run import build_ensembles
from lit_safety.ensembles.spec import SpecError
from lit_safety.members import client
from lit_safety.sweep import load_spec, run_sweep
from tests.conftest import TinyBackbone, private_tracking_store
from tests.fake_deepaccident import FakeSpec, make_fake_deepaccident

QUIET = dict(log=lambda *a, **k: None)
# one xdist worker runs this module (make test: --dist loadgroup), so its registry is built once;
# these tests check the tables and the registry, not how well a baseline learns
pytestmark = [
    pytest.mark.xdist_group("ensemble-registry"),
    pytest.mark.usefixtures("quick_learner"),
]


@pytest.fixture(scope="module")
def registry(tmp_path_factory, migrated_mlflow_db):
    """Pools of two members for every (method, backbone) and a large one each for iDBF and SABLAS,
    in a private store."""
    tmp = tmp_path_factory.mktemp("ens")
    mp = pytest.MonkeyPatch()
    mp.setenv("MLFLOW_TRACKING_URI", private_tracking_store(tmp / "mlruns", migrated_mlflow_db))
    spec = FakeSpec(
        towns=("Town01", "Town02", "Town03", "Town04"),
        split_of_town={"Town01": "train", "Town02": "val", "Town03": "test", "Town04": "test"},
    )
    root = make_fake_deepaccident(tmp / "da", spec)
    s = read_scenarios(root)
    for name in ("tiny", "tiny2"):
        embed(s, TinyBackbone(name), progress=False, workers=0)
    sweep = {
        "name": "p",
        "data": str(root),
        "storage": f"sqlite:///{tmp / 'sweep.db'}",
        "ood_towns": ["Town04"],
        "trials": 2,
        "pool_size": 2,
        "max_epochs": 1,
        "batch_size": 8,
        "pruning": False,
        "grid": {"methods": ["idbf", "sablas", "dh"], "backbones": ["tiny", "tiny2"]},
        "search": {"lr": {"low": 1e-4, "high": 1e-2, "log": True}},
    }
    (tmp / "sweep.yaml").write_text(yaml.safe_dump(sweep))
    run_sweep(load_spec(tmp / "sweep.yaml"), **QUIET)
    # the large single models: one each, as the paper's rows are
    sweep |= {
        "trials": 1,
        "pool_size": 1,
        "grid": {"methods": ["idbf", "sablas"], "backbones": ["tiny"], "heads": ["deeper"]},
    }
    (tmp / "large.yaml").write_text(yaml.safe_dump(sweep))
    run_sweep(load_spec(tmp / "large.yaml"), **QUIET)
    yield tmp, root
    mp.undo()


def ensemble_spec(tmp, root, **over):
    spec = {
        "name": "e",
        "data": str(root),
        "ood_towns": ["Town04"],
        "pool": "p",
        "methods": ["idbf", "sablas", "dh"],
        "backbones": ["tiny", "tiny2"],
        "large": {"methods": ["idbf", "sablas"], "backbone": "tiny", "heads": ["deeper"]},
        "table2": {"backbone": "tiny"},
        "bootstrap": 20,
        "reports": str(tmp / "reports"),
        "consensus": {
            "specialized": {
                "m1": {"model": "sablas-tiny2", "pool": "p"},
                "m2": {"model": "dh-tiny2", "pool": "p"},
            },
            "non_specialized": {
                "m1": {"model": "idbf-tiny", "version": 1},
                "m2": {"model": "sablas-tiny", "alias": "p-1"},
            },
        },
    }
    spec |= over
    path = tmp / "ensembles.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def test_build_writes_every_table_from_the_registry(registry, monkeypatch):
    tmp, root = registry
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp / 'mlruns' / 'mlflow.db'}")
    # the dry run, as a user runs it: it lists the pools from the registry and scores nothing,
    # with neither Lightning nor the build's modules loaded (8 s where the build's imports took 12)
    code = (
        "import sys; from lit_safety.cli import main; "
        f"main(['ensembles', '--spec', {str(ensemble_spec(tmp, root))!r}, '--dry-run']); "
        "assert 'lightning' not in sys.modules and 'lit_safety.ensembles.run' not in sys.modules"
    )
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp / 'mlruns' / 'mlflow.db'}"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "pool idbf-tiny: v1, v2" in out.stdout and "dry run, nothing scored" in out.stdout
    assert not (tmp / "reports" / "e").exists()
    folder = build_ensembles(str(ensemble_spec(tmp, root)), **QUIET)
    for stem in ("table1", "table2", "consensus"):
        for ext in ("csv", "md", "tex"):
            assert (folder / f"{stem}.{ext}").stat().st_size > 0
    t1 = pd.read_csv(folder / "table1.csv")
    assert (
        len(t1) == 3 * 5 * 3 + 6 + 2
    )  # aggregations x method sets x backbone sets, members, large
    assert set(t1["Aggr. method"]) >= {
        "Majority voting",
        "Averaging (w=1/N)",
        "Weighted averaging",
        "Member models",
        "Large single models (deeper)",
    }
    assert t1["Safe actions"].str.match(r"^\d").all()
    dh_rows = t1[t1["Training method"] == "DH"]
    assert (dh_rows["Safe states"] == "-").all()  # DH has no state decisions
    results = json.loads((folder / "results.json").read_text())
    cons = {r["setting"]: r for r in results["consensus"]}
    assert cons["specialized"]["combinations"] == 4 and cons["non_specialized"]["combinations"] == 1
    assert 0.0 <= cons["specialized"]["m3_calls"] <= 1.0
    assert {r["test_set"] for r in results["table2"]} == {"IND", "OOD"}
    claims = json.loads((folder / "claims.json").read_text())
    families = {c["family"] for c in claims}
    assert families == {"vision", "vs_mean", "vs_best", "multi_backbone", "eir", "consensus"}
    for c in claims:  # each claim: sizes, the paired difference, its interval, one verdict
        assert c["verdict"] in ("holds", "fails", "not significant", "holds (guaranteed)")
        if c["family"] in ("vision", "vs_mean", "vs_best", "multi_backbone"):
            lo, hi = c["ci"]
            assert lo <= c["delta"] + 1e-9 and c["delta"] - 1e-9 <= hi and c["n_scenarios"] >= 1
            assert c["verdict"] == ("holds" if lo > 0 else "fails" if hi < 0 else "not significant")
    assert sum(c["family"] == "vs_best" for c in claims) == 3 * 5 * 3
    assert "Minimum detectable difference" in (folder / "claims.md").read_text()
    vision = (folder / "vision.md").read_text()  # both baselines: the fake data has label files
    assert "control only (gradient boosting)" in vision and "| objects-gbm " in vision
    assert any(
        c["claim"].startswith("perfect perception beats vision: ground truth (gradient boosting")
        for c in claims
    )
    assert (folder / "ensemble_vs_members.png").exists() and (folder / "eir.png").exists()
    runs = client().search_runs([client().get_experiment_by_name("ensembles").experiment_id])
    assert runs and runs[0].data.params["members.idbf-tiny"] == "v1,v2"
    # every Table 1 ensemble is registered, fitted as it was scored
    aliases = client().get_registered_model("ensemble-e").aliases
    assert len(aliases) == 3 * 5 * 3 and "weighted-sablas_idbf-tiny_tiny2" in aliases
    row = next(
        r
        for r in results["table1"]
        if r["aggregation"] == "weighted"
        and r["methods"] == "SABLAS-IDBF"
        and r["backbones"] == "tiny+tiny2"
    )
    ens, mv = load_ensemble("ensemble-e", alias="weighted-sablas_idbf-tiny_tiny2")
    np.testing.assert_allclose(ens.aggregator.params()["weights"], row["weights"], rtol=1e-6)
    assert ens.keys == mv.tags["members"].split(",") and len(ens.keys) == 8
    assert set(ens.backbones) == {"tiny", "tiny2"}


def test_missing_pools_fail_before_scoring_and_are_listed(registry, monkeypatch):
    tmp, root = registry
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp / 'mlruns' / 'mlflow.db'}")
    path = ensemble_spec(tmp, root, backbones=["tiny", "tiny3"], name="missing")
    with pytest.raises(SpecError, match="no members for: idbf-tiny3 .*sablas-tiny3 .*dh-tiny3"):
        build_ensembles(str(path), **QUIET)
    assert not (tmp / "reports" / "missing").exists()


def test_pools_score_on_a_separately_collected_score_only_set(registry, monkeypatch):
    tmp, root = registry
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp / 'mlruns' / 'mlflow.db'}")
    # every scenario of this set is held out: it has no train or val split of its own
    spec = FakeSpec(
        towns=("Town05", "Town06"), frames=25, split_of_town={"Town05": "test", "Town06": "test"}
    )
    other = make_fake_deepaccident(tmp / "other", spec)
    for name in ("tiny", "tiny2"):
        embed(read_scenarios(other), TinyBackbone(name), progress=False, workers=0)
    small = dict(
        methods=["idbf", "dh"],
        backbones=["tiny"],
        large={},
        consensus={},
        table2={"backbone": "tiny"},
    )
    folder = build_ensembles(
        str(ensemble_spec(tmp, root, name="scored", **small)), eval_data=[str(other)], **QUIET
    )
    sub = folder / "eval-other"
    t1 = pd.read_csv(sub / "table1.csv")
    assert len(t1) == 3 * 2 + 2  # aggregations x method sets (IDBF, DH), then the member rows
    results = json.loads((sub / "results.json").read_text())
    assert results["sizes"]["test"]["scenarios"] == 4  # the other set's scenarios, all of them
    weighted = [r for r in results["table1"] if r["aggregation"] == "weighted"]
    main = {
        (r["methods"], r["backbones"]): r["weights"]
        for r in json.loads((folder / "results.json").read_text())["table1"]
        if r["aggregation"] == "weighted"
    }
    for r in weighted:  # the weights were learned on the pools' own validation split, not re-fitted
        assert r["weights"] == pytest.approx(main[(r["methods"], r["backbones"])])
    assert json.loads((sub / "claims.json").read_text())


def test_a_score_only_set_from_other_backbone_weights_is_refused(registry, monkeypatch, tmp_path):
    tmp, root = registry
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp / 'mlruns' / 'mlflow.db'}")
    other = make_fake_deepaccident(
        tmp_path / "other2", FakeSpec(towns=("Town07",), split_of_town={"Town07": "test"})
    )
    for name in ("tiny", "tiny2"):
        b = TinyBackbone(name)
        torch.nn.init.constant_(b.proj.bias, 0.5)  # other weights
        embed(read_scenarios(other), b, progress=False, workers=0)
    with pytest.raises(ValueError, match="re-embed it with the same weights"):
        build_ensembles(
            str(ensemble_spec(tmp, root, name="refused")), eval_data=[str(other)], **QUIET
        )
    assert not (tmp / "reports" / "refused").exists()  # refused before any scoring


def test_members_trained_on_another_split_are_refused(registry, monkeypatch):
    # the members held out Town04; a spec that does not would score them on their own training towns
    tmp, root = registry
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp / 'mlruns' / 'mlflow.db'}")
    path = ensemble_spec(tmp, root, ood_towns=[], name="other-split")
    with pytest.raises(SpecError, match=r"idbf-tiny:\d+ was trained on another split"):
        build_ensembles(str(path), **QUIET)
    assert not (tmp / "reports" / "other-split").exists()


def test_an_aggregator_plugin_reaches_table_1_its_claims_and_its_plots(registry, monkeypatch):
    """The worked example ``unanimous`` (one file, registered) named in a spec's aggregations:
    its rows, claims and plot colours come from the registry, with no table code to edit."""
    tmp, root = registry
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp / 'mlruns' / 'mlflow.db'}")
    path = ensemble_spec(
        tmp,
        root,
        name="plug",
        methods=["idbf"],
        backbones=["tiny"],
        large={},
        table2={},
        consensus={},
        register=False,
        aggregations=["unanimous", "majority"],
    )
    folder = build_ensembles(str(path), **QUIET)
    t1 = pd.read_csv(folder / "table1.csv")
    groups = list(dict.fromkeys(t1["Aggr. method"]))
    assert groups[:2] == ["Unanimity", "Majority voting"] and "Weighted averaging" not in groups
    claims = json.loads((folder / "claims.json").read_text())
    assert any(c["claim"].startswith("Unanimity IDBF tiny") for c in claims)
    from lit_safety.ensembles.report import colour_legend

    rows = json.loads((folder / "results.json").read_text())["table1"]
    assert (
        colour_legend([r for r in rows if r["aggregation"] != "member"])
        == "blue unanimous, orange majority"
    )
    bad = ensemble_spec(tmp, root, name="bad", aggregations=["consensus"])
    with pytest.raises(
        SpecError, match="aggregations: 'consensus' is not an aggregator Table 1 can build"
    ):
        build_ensembles(str(bad), **QUIET)

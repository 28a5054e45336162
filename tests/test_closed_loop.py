import pandas as pd
import yaml

from lit_safety.backbones import create_backbone
from lit_safety.data.highway import CollectConfig, collect
from lit_safety.data.scenarios import read_scenarios
from lit_safety.data.store import embed
from lit_safety.data.synthetic import SyntheticDataModule
from lit_safety.filter.closed_loop import evaluate
from lit_safety.members import client
from lit_safety.train import TrainConfig, train_member


def test_short_closed_loop_run_writes_its_table(tmp_path, tracking):
    data = tmp_path / "hw"
    collect(CollectConfig(out=str(data), scenario_types=["merge"], episodes_per_type=1, seconds=1.0,
                          view_size=32, workers=1), progress=False)  # fmt: skip
    embed(read_scenarios(data), create_backbone("random-vit"), progress=False, workers=0)
    for method in ("dh", "idbf"):  # members over random-vit's 5 x 128 embeddings, as the views give
        dm = SyntheticDataModule(200, cameras=5, dim=128, backbone="random-vit")
        r = train_member(TrainConfig(method=method, backbone="random-vit", max_epochs=1, progress=False,
                                     out=str(tmp_path / "m")), datamodule=dm)  # fmt: skip
        client().set_registered_model_alias(f"{method}-random-vit", "cl-1", r.version)
    spec = {
        "name": "cl", "data": str(data), "reports": str(tmp_path / "reports"), "episodes": 1, "seconds": 1.5,
        "scenario_types": {"ind": ["merge"], "ood": ["two-way"]}, "workers": 1,
        "filters": [
            {"name": "none", "aggregation": "none"},
            {"name": "oracle", "aggregation": "oracle"},
            {"name": "brake@dh", "aggregation": "random-brake", "rate": "match:dh"},
            {"name": "dh", "aggregation": "member", "members": [{"model": "dh-random-vit", "pool": "cl"}]},
            {"name": "vote", "aggregation": "majority", "members": [{"model": "dh-random-vit", "pool": "cl"},
                                                                     {"model": "idbf-random-vit", "pool": "cl"}]},
        ],
    }  # fmt: skip
    path = tmp_path / "cl.yaml"
    path.write_text(yaml.safe_dump(spec))
    folder = evaluate(str(path), log=lambda *a, **k: None)
    table = pd.read_csv(folder / "closed_loop.csv")
    assert len(table) == 10 and set(table["filter"]) == {"none", "oracle", "brake@dh", "dh", "vote"}
    assert set(table["split"]) == {"ind", "ood"}
    none = table[table["filter"] == "none"]
    assert (none.interventions_per_step == 0).all() and (none.mean_correction == 0).all()
    assert (none.stall == 0).all()  # the unfiltered car is the yardstick of progress
    assert (table[table["filter"].isin(["dh", "vote"])].backbone_ms > 0).all()
    for col in (
        "collision",
        "off_road",
        "stall",
        "corner_steps",
        "fallback_steps",
        "false_intervention_rate",
    ):
        assert table[col].between(0, 1).all()
    tests = pd.read_csv(folder / "closed_loop_tests.csv")
    # each learned filter against no filter, and the random braking matched to it; not the oracle
    assert set(zip(tests["filter"], tests["against"], strict=True)) == {
        ("dh", "none"),
        ("vote", "none"),
        ("dh", "brake@dh"),
    }
    assert set(tests.fewer_failures) <= {"holds", "fails", "not significant"}
    assert (folder / "closed_loop.png").exists()

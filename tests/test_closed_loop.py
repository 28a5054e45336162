import numpy as np
import pandas as pd
import pytest
import yaml

from lit_safety.backbones import create_backbone
from lit_safety.data.collect_config import replay_settings
from lit_safety.data.embedding import embed
from lit_safety.data.highway import CollectConfig, collect
from lit_safety.data.scenarios import read_scenarios
from lit_safety.data.synthetic import SyntheticDataModule
from lit_safety.filter.closed_loop import evaluate
from lit_safety.filter.policy import SpecError
from lit_safety.members import client
from lit_safety.train import TrainConfig, train_member


def test_short_closed_loop_run_writes_its_table(tmp_path, tracking):
    data = tmp_path / "hw"
    collect(
        CollectConfig(
            out=str(data),
            scenario_types=["merge"],
            episodes_per_type=1,
            seconds=1.0,
            view_size=32,
            workers=1,
        ),
        progress=False,
    )
    embed(read_scenarios(data), create_backbone("random-vit"), progress=False, workers=0)
    for method in ("dh", "idbf"):  # members over random-vit's 5 x 128 embeddings, as the views give
        dm = SyntheticDataModule(200, cameras=5, dim=128, backbone="random-vit")
        r = train_member(
            TrainConfig(
                method=method,
                backbone="random-vit",
                max_epochs=1,
                progress=False,
                out=str(tmp_path / "m"),
            ),
            datamodule=dm,
        )
        client().set_registered_model_alias(f"{method}-random-vit", "cl-1", r.version)
    register_test_ensemble(tmp_path)
    spec = {
        "name": "cl",
        "data": str(data),
        "reports": str(tmp_path / "reports"),
        "episodes": 1,
        "seconds": 1.5,
        "scenario_types": {"ind": ["merge"], "ood": ["two-way"]},
        "workers": 1,
        "filters": [
            {"name": "none", "aggregation": "none"},
            {"name": "oracle", "aggregation": "oracle"},
            {"name": "brake@dh", "aggregation": "random-brake", "rate": "match:dh"},
            {
                "name": "dh",
                "aggregation": "member",
                "members": [{"model": "dh-random-vit", "pool": "cl"}],
            },
            {"name": "ens", "ensemble": {"model": "ensemble-cl", "alias": "uniform-both"}},
            {
                "name": "vote",
                "aggregation": "majority",
                "members": [
                    {"model": "dh-random-vit", "pool": "cl"},
                    {"model": "idbf-random-vit", "pool": "cl"},
                ],
            },
        ],
    }
    path = tmp_path / "cl.yaml"
    path.write_text(yaml.safe_dump(spec))
    folder = evaluate(str(path), log=lambda *a, **k: None)
    table = pd.read_csv(folder / "closed_loop.csv")
    assert len(table) == 12 and set(table["filter"]) == {
        "none",
        "oracle",
        "brake@dh",
        "dh",
        "vote",
        "ens",
    }
    assert set(table["split"]) == {"ind", "ood"}
    none = table[table["filter"] == "none"]
    assert (none.interventions_per_step == 0).all() and (none.mean_correction == 0).all()
    assert (none.stall == 0).all()  # the unfiltered car is the yardstick of progress
    assert (table[table["filter"].isin(["dh", "vote", "ens"])].backbone_ms > 0).all()
    for col in (
        "collision",
        "off_road",
        "stall",
        "corner_steps",
        "fallback_steps",
        "false_intervention_rate",
        "true_intervention_rate",
    ):
        assert table[col].between(0, 1).all()
    tests = pd.read_csv(folder / "closed_loop_tests.csv")
    # each learned filter against no filter, and the random braking matched to it; not the oracle
    assert set(zip(tests["filter"], tests["against"], strict=True)) == {
        ("dh", "none"),
        ("vote", "none"),
        ("ens", "none"),
        ("dh", "brake@dh"),
    }
    assert set(tests.fewer_failures) <= {"holds", "fails", "not significant"}
    assert (folder / "closed_loop.png").exists()

    # pools: the same member behind two pool names drives the same episodes; the tests gain the
    # pooled rows. A pool not made yet is a one-line error that says how to make it
    client().set_registered_model_alias(
        "dh-random-vit",
        "cl2-1",
        client().get_model_version_by_alias("dh-random-vit", "cl-1").version,
    )
    pools = {
        **spec,
        "name": "clp",
        "scenario_types": {"ind": ["merge"]},
        "filters": [
            {"name": "none", "aggregation": "none"},
            {
                "name": "p",
                "aggregation": "member",
                "members": [{"model": "dh-random-vit"}],
                "pools": ["cl", "cl2"],
            },
            {"name": "rb", "aggregation": "random-brake", "rate": "match:p"},
        ],
    }
    path.write_text(yaml.safe_dump(pools))
    folder = evaluate(str(path), log=lambda *a, **k: None)
    episodes = pd.read_csv(folder / "closed_loop_episodes.csv").set_index("filter")
    assert episodes.loc["p@cl"].progress == episodes.loc["p@cl2"].progress
    tests = pd.read_csv(folder / "closed_loop_tests.csv")
    assert {("p (2 pools)", "none"), ("p (2 pools)", "rb"), ("p@cl", "rb@cl")} <= set(
        zip(tests["filter"], tests["against"], strict=True)
    )
    pools["filters"][1]["pools"] = ["cl", "cl-s9"]
    path.write_text(yaml.safe_dump(pools))
    with pytest.raises(
        SpecError, match=r"p@cl-s9 resolves to no registered members \(is pool cl-s9 made"
    ):
        evaluate(str(path), log=lambda *a, **k: None)


def register_test_ensemble(tmp_path) -> None:
    """The two members' average as the registered ensemble ``ensemble-cl@uniform-both``."""
    import mlflow

    from lit_safety.aggregators import create_aggregator
    from lit_safety.ensembles.artifact import FittedEnsemble
    from lit_safety.ensembles.registered import register_ensemble
    from lit_safety.members import experiment_id, load_member

    loaded = [load_member(f"{m}-random-vit", alias="cl-1") for m in ("dh", "idbf")]
    fitted = FittedEnsemble(
        create_aggregator("uniform"),
        [m for m, _ in loaded],
        [{"name": mv.name, "version": mv.version} for _, mv in loaded],
    )
    with mlflow.start_run(experiment_id=experiment_id("ensembles")) as run:
        register_ensemble(fitted, "ensemble-cl", "uniform-both", run.info.run_id)


def spec_file(tmp_path, filters) -> str:
    import yaml

    path = tmp_path / "cl.yaml"
    path.write_text(yaml.safe_dump({"name": "t", "data": "d", "filters": filters}))
    return str(path)


def test_every_registry_aggregation_is_a_closed_loop_filter_and_others_are_named(tmp_path):
    from lit_safety.filter.closed_loop import load_spec
    from lit_safety.filter.policy import SpecError, filter_kinds

    assert {"uniform", "weighted", "majority", "consensus", "member", "average"} <= set(
        filter_kinds()
    )
    with pytest.raises(SpecError, match="aggregation 'median' is not one of"):
        load_spec(spec_file(tmp_path, [{"name": "m", "aggregation": "median"}]))
    with pytest.raises(SpecError, match="ensemble must be {model: ensemble-<spec>, alias: A}"):
        load_spec(spec_file(tmp_path, [{"name": "e", "ensemble": {"model": "ensemble-demo"}}]))
    with pytest.raises(SpecError, match="takes its members and aggregation from the registered"):
        load_spec(
            spec_file(
                tmp_path,
                [
                    {
                        "name": "e",
                        "aggregation": "majority",
                        "ensemble": {"model": "ensemble-demo", "alias": "a"},
                    }
                ],
            )
        )
    spec = load_spec(
        spec_file(tmp_path, [{"name": "e", "ensemble": {"model": "ensemble-demo", "version": 3}}])
    )
    assert spec.filters[-1].aggregation == "ensemble"
    assert spec.filters[-1].ensemble.selector() == {
        "name": "ensemble-demo",
        "alias": None,
        "version": 3,
    }


def test_weighted_and_consensus_filters_check_their_members():
    from lit_safety.filter.filter_spec import FilterSpec
    from lit_safety.filter.policy import SpecError

    def aggregator(raw: dict, keys: list[str]):
        return FilterSpec.parse("spec.yaml", raw).aggregator(keys)

    keys = ["idbf:1", "idbf:2"]
    agg = aggregator({"name": "w", "aggregation": "weighted", "weights": [0.3, 0.7]}, keys)
    assert agg.filter_weights(2).tolist() == pytest.approx([0.3, 0.7])
    with pytest.raises(SpecError, match="weighted needs 2 weights"):
        aggregator({"name": "w", "aggregation": "weighted", "weights": [1.0]}, keys)
    with pytest.raises(SpecError, match=r"not found: \['sablas:9'\]"):
        aggregator(
            {
                "name": "c",
                "aggregation": "consensus",
                "consensus": {"m1": "idbf:1", "m2": "sablas:9"},
            },
            keys,
        )
    c = aggregator(
        {"name": "c", "aggregation": "consensus", "consensus": {"m1": "idbf:1", "m2": "idbf:2"}},
        keys,
    )
    assert (c.m1, c.m2, c.m3) == ("idbf:1", "idbf:2", keys)


def test_a_paired_verdict_needs_the_exact_test_too():
    from lit_safety.filter.closed_loop import ClosedLoopSpec
    from lit_safety.filter.closed_loop_report import paired_tests

    spec = ClosedLoopSpec(
        filters=[{"name": "none", "aggregation": "none"}, {"name": "f", "aggregation": "majority"}]
    )

    def episodes(n_fail_none, n):
        rows = [
            {"seed": s, "filter": "none", "failed": s < n_fail_none, "progress": 100.0}
            for s in range(n)
        ]
        return pd.DataFrame(
            rows
            + [{"seed": s, "filter": "f", "failed": False, "progress": 100.0} for s in range(n)]
        )

    # two episodes, both failing without the filter: the bootstrap says [-1, -1], McNemar p = 0.5
    two = paired_tests(episodes(2, 2), spec, n_boot=200).iloc[0]
    assert two.ci == "[-1.000, -1.000]" and two.mcnemar_p == 0.5
    assert two.fewer_failures == "not significant"
    many = paired_tests(episodes(12, 30), spec, n_boot=500).iloc[
        0
    ]  # 12 discordant pairs: p < 0.001
    assert many.mcnemar_p < 0.001 and many.fewer_failures == "holds"
    assert many.progress_diff_m == 0 and many.more_progress == "not significant"


def test_an_oracle_with_a_matched_baseline_is_tested_against_it_only():
    from lit_safety.filter.closed_loop import ClosedLoopSpec
    from lit_safety.filter.closed_loop_report import paired_tests

    spec = ClosedLoopSpec(
        filters=[
            {"name": "none", "aggregation": "none"},
            {"name": "o", "aggregation": "oracle-brake"},
            {"name": "o2", "aggregation": "oracle"},
            {"name": "r", "aggregation": "random-brake", "rate": "match:o"},
            {"name": "c", "aggregation": "objects-risk", "rate": 0.1},
            {"name": "rc", "aggregation": "random-brake", "rate": "match:c"},
        ]
    )
    # 30 episodes: the random baseline fails the first 10, the oracle none: 10 to 0
    fails = {"none": 20, "o": 0, "o2": 0, "r": 10, "c": 5, "rc": 10}
    rows = [
        {"seed": s, "filter": n, "failed": s < k, "progress": 100.0}
        for n, k in fails.items()
        for s in range(30)
    ]
    t = paired_tests(pd.DataFrame(rows), spec, n_boot=500).set_index(["filter", "against"])
    # o2 has no matched baseline: untested; the learned baseline c, a target too, meets neither o
    # nor another target, but none and its own random twin
    assert sorted(t.index) == [("c", "none"), ("c", "rc"), ("o", "none"), ("o", "r")]
    row = t.loc[("o", "r")]
    assert row.failure_diff == pytest.approx(-1 / 3) and row.baseline_only_fails == 10
    assert row.fewer_failures == "holds"


def test_the_paired_progress_difference_is_resampled_by_episode():
    from lit_safety.filter.closed_loop import ClosedLoopSpec
    from lit_safety.filter.closed_loop_report import paired_tests

    spec = ClosedLoopSpec(
        filters=[{"name": "none", "aggregation": "none"}, {"name": "f", "aggregation": "majority"}]
    )
    # 40 episodes; the filter drives 4 m farther on every one: the difference is exactly 4 m and
    # every resample says so. With ±4 m of alternating noise on top, half the episodes gain 8 m
    # and half 0, so the mean stays 4 and the interval (sd 4 / sqrt(40) = 0.63) excludes 0
    base = np.linspace(120, 180, 40)
    for gain, lo in ((np.full(40, 4.0), 4.0), (4.0 + 4.0 * (-1.0) ** np.arange(40), 2.0)):
        rows = [
            {"seed": s, "filter": "none", "failed": False, "progress": base[s]} for s in range(40)
        ]
        rows += [
            {"seed": s, "filter": "f", "failed": False, "progress": base[s] + gain[s]}
            for s in range(40)
        ]
        t = paired_tests(pd.DataFrame(rows), spec, n_boot=500).iloc[0]
        lo_ci, hi_ci = (float(x) for x in t.progress_ci.strip("[]").split(","))
        assert t.progress_diff_m == pytest.approx(4.0) and t.more_progress == "holds"
        assert lo <= lo_ci <= 4.0 <= hi_ci <= 8.0 - lo
    # a filter that loses 4 m on every episode: "fails"
    rows = [
        {"seed": s, "filter": n, "failed": False, "progress": base[s] - 4.0 * (n == "f")}
        for s in range(40)
        for n in ("none", "f")
    ]
    assert paired_tests(pd.DataFrame(rows), spec, n_boot=200).iloc[0].more_progress == "fails"


def test_a_filter_of_members_from_different_splits_is_refused():
    from lit_safety.ensembles.spec import MemberRef
    from lit_safety.filter.operating_point import check_one_split
    from lit_safety.filter.policy import SpecError

    ref = lambda v, h: MemberRef("idbf-x", v, "idbf", "x", "member", "", "", h)  # noqa: E731
    check_one_split("ok", [ref("1", "aaa"), ref("2", "aaa"), ref("3", "")])  # "": not recorded
    with pytest.raises(
        SpecError, match=r"filter bad: .*different splits \(aaa: idbf-x:1; bbb: idbf-x:2\)"
    ):
        check_one_split("bad", [ref("1", "aaa"), ref("2", "bbb")])


def test_a_dataset_replays_with_its_own_camera_trail(tmp_path):
    # collected with a trail: replayed with it; collected before the setting existed: with none,
    # so a member sees in closed loop the frames it was trained on
    import json

    def replay(settings: dict) -> dict:
        (tmp_path / "dataset.json").write_text(json.dumps({"settings": settings}))
        return replay_settings(tmp_path)

    new = replay({"motion_trail": [0.3, 0.15], "view_size": 32})
    assert new["motion_trail"] == [0.3, 0.15] and new["view_size"] == 32
    assert CollectConfig(**new).motion_trail == [0.3, 0.15]
    old = replay({"view_size": 32, "unknown": 1})
    assert CollectConfig(**old).motion_trail == []
    assert "unknown" not in old and old["out"] == str(tmp_path)


def test_intervention_rates_split_by_the_simulators_verdict_on_u_ref():
    from lit_safety.filter.closed_loop_report import mark_failures, summary

    # filter f, 2 episodes: 10 + 10 steps, u_ref safe on 6 + 4 of them; 5 + 3 interventions,
    # 2 + 1 of them on safe steps -> false 3 / 10, true (3 + 2) / (4 + 6) = 0.5, rate 8 / 20
    base = {
        "split": "ind",
        "collided": False,
        "off_road": False,
        "progress": 100.0,
        "steps": 10,
        "normal_driver": False,
        "correction": 0.0,
        "corner_steps": 0,
        "off_road_steps": 0,
        "fallback_steps": 0,
        "reward": 0.0,
        "backbone_ms": 0.0,
        "heads_ms": 0.0,
        "qp_ms": 0.0,
    }
    rows = [
        {
            **base,
            "filter": "none",
            "seed": s,
            "interventions": 0,
            "false_interventions": 0,
            "ref_safe_steps": 5,
        }
        for s in (1, 2)
    ]
    rows += [
        {
            **base,
            "filter": "f",
            "seed": 1,
            "interventions": 5,
            "false_interventions": 2,
            "ref_safe_steps": 6,
        },
        {
            **base,
            "filter": "f",
            "seed": 2,
            "interventions": 3,
            "false_interventions": 1,
            "ref_safe_steps": 4,
        },
    ]
    t = summary(mark_failures(pd.DataFrame(rows), 0.5)).set_index("filter")
    assert t.loc["f", "interventions_per_step"] == pytest.approx(0.4)
    assert t.loc["f", "false_intervention_rate"] == pytest.approx(0.3)
    assert t.loc["f", "true_intervention_rate"] == pytest.approx(0.5)
    assert t.loc["none", "true_intervention_rate"] == 0


def test_control_risk_brakes_where_the_controls_foretell_a_failure():
    """Known answer: on the training frames a control is unsafe iff its acceleration exceeds 2
    m/s²; braking at the top half of their risk brakes u_ref = (3, 0.1) and passes (-1, 0.1)."""
    import numpy as np
    from sklearn.ensemble import HistGradientBoostingClassifier

    from lit_safety.data.matching import control_history
    from lit_safety.data.simulator import BOUNDS
    from lit_safety.filter.risk_baselines import RiskBaseline

    rng = np.random.default_rng(0)
    controls = np.c_[rng.uniform(-4, 4, 400), rng.uniform(-0.1, 0.1, 400)]
    x = control_history(controls, np.repeat(np.arange(40), 10))
    model = HistGradientBoostingClassifier(random_state=0).fit(x, controls[:, 0] > 2)
    train_risk = model.predict_proba(x)[:, 1]
    policy = RiskBaseline(model, train_risk, rate=0.5)
    assert policy.threshold == pytest.approx(np.quantile(train_risk, 0.5))
    policy.reset(0)
    braked = policy.act(None, None, np.array([3.0, 0.1]), True)
    assert braked.intervened and braked.u.tolist() == [BOUNDS[0][0], 0.1]
    passed = policy.act(None, None, np.array([-1.0, 0.1]), True)
    assert not passed.intervened and passed.u.tolist() == [-1.0, 0.1]
    assert [u.tolist() for u in policy.applied] == [[BOUNDS[0][0], 0.1], [-1.0, 0.1]]
    never = RiskBaseline(model, train_risk, rate=0.0)
    never.reset(0)
    assert not never.act(None, None, np.array([3.0, 0.1]), True).intervened


def test_a_worker_that_cannot_build_its_filters_raises_the_error_in_its_first_episode(
    monkeypatch,
):
    """An initializer's exception only breaks a process pool (a traceback, BrokenProcessPool);
    raised by the job, it reaches the parent and the CLI's one-line error (exit 2).
    """
    from lit_safety.backbones.base import MissingWeights
    from lit_safety.filter import closed_loop

    def no_weights(*args):
        raise MissingWeights("ae-conv has no weights at /nowhere")

    monkeypatch.setattr(closed_loop, "build_policies", no_weights)
    closed_loop._init_worker(closed_loop.Setting(spec=None, collect={}, steps=1), {})
    with pytest.raises(MissingWeights, match="/nowhere"):
        closed_loop._episode_job(("ind", "merge", 0, 1))


def test_oracle_brake_brakes_straight_exactly_where_the_simulator_calls_u_ref_unsafe():
    import numpy as np

    from lit_safety.data.simulator import BOUNDS
    from lit_safety.filter.policies import OracleBrake

    policy = OracleBrake()
    policy.reset(0)
    kept = policy.act(None, None, np.array([2.0, 0.3]), True)
    assert not kept.intervened and kept.u.tolist() == [2.0, 0.3]
    braked = policy.act(None, None, np.array([2.0, 0.3]), False)
    assert braked.intervened and braked.u.tolist() == [BOUNDS[0][0], 0.3]


def test_pools_replicate_a_filter_and_its_matched_baseline(tmp_path):
    from lit_safety.config import ConfigError
    from lit_safety.filter.closed_loop import load_spec

    spec = {
        "name": "pv",
        "data": str(tmp_path),
        "scenario_types": {"ind": ["highway"]},
        "filters": [
            {
                "name": "f",
                "aggregation": "majority",
                "members": [{"model": "dh-x"}],
                "pools": ["a", "b"],
            },
            {"name": "rb", "aggregation": "random-brake", "rate": "match:f"},
            {"name": "no-accel", "aggregation": "no-accel"},
        ],
    }
    path = tmp_path / "pv.yaml"
    path.write_text(yaml.safe_dump(spec))
    got = {f.name: f for f in load_spec(str(path)).filters}
    assert list(got) == ["none", "f@a", "f@b", "rb@a", "rb@b", "no-accel"]
    assert got["f@b"].members == [{"model": "dh-x", "pool": "b"}] and got["f@b"].pools is None
    assert got["rb@a"].rate == "match:f@a" and got["rb@b"].replica_of == "rb"
    for bad, match in (
        ({"pools": ["a"]}, "two or more distinct"),
        ({"pools": ["a", "a"]}, "two or more distinct"),
        ({"members": None}, "pools needs members"),
        ({"members": [{"model": "dh-x", "pool": "c"}]}, "members name a model only"),
    ):
        f = {**spec["filters"][0], **bad}
        f = {k: v for k, v in f.items() if v is not None}
        path.write_text(yaml.safe_dump({**spec, "filters": [f]}))
        with pytest.raises(ConfigError, match=match):  # a SpecError is a ConfigError: exit 2
            load_spec(str(path))


def test_a_filter_over_pools_is_tested_pooled_against_each_baseline():
    from lit_safety.filter.closed_loop_report import paired_tests
    from lit_safety.filter.closed_loop_spec import ClosedLoopSpec, replicate_pools
    from lit_safety.filter.filter_spec import FilterSpec

    filters = replicate_pools(
        [
            FilterSpec(name="none", aggregation="none"),
            FilterSpec(name="f", aggregation="majority", members=[{}], pools=["a", "b"]),
            FilterSpec(name="rb", aggregation="random-brake", rate="match:f"),
        ]
    )
    spec = ClosedLoopSpec(filters=filters)
    # 40 episodes: no filter fails on the first 20, rb@a on the first 10, rb@b on the first 20,
    # both pools' filters on none. Pooled against rb, per episode: -1 (s < 10), -0.5 (s < 20), 0
    fails = {"none": 20, "f@a": 0, "f@b": 0, "rb@a": 10, "rb@b": 20}
    rows = [
        {"seed": s, "filter": n, "failed": s < k, "progress": 150.0 + (n == "f@a")}
        for n, k in fails.items()
        for s in range(40)
    ]
    t = paired_tests(pd.DataFrame(rows), spec, n_boot=500).set_index(["filter", "against"])
    pooled = t.loc[("f (2 pools)", "rb")]
    assert pooled.failure_diff == pytest.approx(-0.375) and pooled.fewer_failures == "holds"
    assert pooled.sign_flip_p < 0.001 and pooled.progress_diff_m == pytest.approx(0.5)
    # its power from the observed spread: sd of (−1 ×10, −0.5 ×10, 0 ×20) is 0.4146, so the
    # SE is 0.4146 / √40 = 0.0656 and the MDD (1.96 + 0.84) × 0.0656 = 0.184 (bootstrap SE)
    assert pooled.mdd == pytest.approx(0.184, rel=0.15)
    assert t.loc[("f (2 pools)", "none")].failure_diff == pytest.approx(-0.5)
    # each pool is still tested on its own, against its own matched baseline only
    assert t.loc[("f@a", "rb@a")].failure_diff == pytest.approx(-0.25)
    assert ("f@a", "rb@b") not in t.index and ("f (2 pools)", "rb@a") not in t.index


def test_an_oracle_with_its_own_horizon_checks_u_ref_itself(monkeypatch):
    import lit_safety.filter.policies as policies

    asked = []

    def rollout(env, control, cf):  # the simulator says: u_ref, held cf.horizon_s, collides
        asked.append(cf.horizon_s)
        return "collision"

    monkeypatch.setattr(policies, "rollout", rollout)
    u_ref = np.array([1.0, 0.1])
    spec_verdict = policies.OracleBrake().act(None, None, u_ref, ref_safe=True)
    assert not spec_verdict.intervened and asked == []  # the spec's verdict: safe, so u_ref
    own = policies.OracleBrake(horizon_s=3.0).act(None, None, u_ref, True)
    assert own.intervened and own.u.tolist() == [policies.BOUNDS[0][0], 0.1] and asked == [3.0]


class _Lane:  # a straight lane along x: local coordinates are the world's
    def local_coordinates(self, p):
        return float(p[0]), float(p[1])

    def position(self, s, lateral):
        return np.array([s, lateral])


class _Scene:
    """An ego 1 m right of a straight lane's centre, heading along it at 20 m/s, nothing ahead."""

    def __init__(self):
        lane = _Lane()
        self.vehicle = type(
            "Ego",
            (),
            {
                "position": np.array([0.0, -1.0]),
                "heading": 0.0,
                "speed": 20.0,
                "LENGTH": 5.0,
                "lane_index": 0,
            },
        )()
        network = type("Net", (), {"get_lane": lambda self, i: lane})()
        self.road = type(
            "Road", (), {"network": network, "neighbour_vehicles": lambda self, v, i: (None, None)}
        )()
        self.unwrapped = self


def test_a_recovery_correction_hands_the_car_to_the_labels_recovery_policy():
    from lit_safety.filter import policies

    # by hand: look-ahead max(5, 0.4·20) = 8 m to (8, 0); alpha = atan2(1, 8); pure pursuit
    # steers atan(2·5·sin(alpha) / √65) = 0.1526 rad, left, back to the centre; speed kept
    steer = np.arctan(10 * np.sin(np.arctan2(1.0, 8.0)) / np.sqrt(65.0))
    assert steer == pytest.approx(0.15264, abs=1e-5)
    env, u_ref = _Scene(), np.array([2.0, -0.3])
    every = policies.RandomBrake(rate=1.0, correction="recovery")
    every.reset(0)
    got = every.act(env, None, u_ref, True)
    assert got.intervened and got.u == pytest.approx([0.0, steer])
    braked = policies.RandomBrake(rate=1.0)
    braked.reset(0)
    assert braked.act(env, None, u_ref, True).u.tolist() == [policies.BOUNDS[0][0], -0.3]
    oracle = policies.OracleBrake(correction="recovery")
    assert oracle.act(env, None, u_ref, True).u.tolist() == u_ref.tolist()  # safe: kept
    assert oracle.act(env, None, u_ref, False).u == pytest.approx([0.0, steer])

    class Online:  # a filter that intervenes, sending its QP control [-1, -0.3]
        applied = None

        def __call__(self, views, u):
            return np.array([-1.0, -0.3]), {"intervened": True, "status": "optimal"}

        def applied_to(self, u):
            Online.applied = u

    learned = policies.Learned.__new__(policies.Learned)
    learned.online, learned.handover = Online(), "recovery"
    learned.online.applied = learned.online.applied_to
    got = learned.act(env, None, u_ref, False)
    assert got.intervened and got.status == "optimal" and got.u == pytest.approx([0.0, steer])
    assert Online.applied == pytest.approx([0.0, steer])  # the members' next window reads it
    learned.handover = "recovery-brake"  # the recovery policy's steering, full braking
    assert learned.act(env, None, u_ref, False).u == pytest.approx([policies.BOUNDS[0][0], steer])
    learned.handover = None
    assert learned.act(env, None, u_ref, False).u.tolist() == [-1.0, -0.3]
    both = policies.RandomBrake(rate=1.0, correction="recovery-brake")
    both.reset(0)
    assert both.act(env, None, u_ref, True).u == pytest.approx([policies.BOUNDS[0][0], steer])


def _road_with_car_ahead(gap: float):
    """An ego at 20 m/s heading +x, and one car ``gap`` m ahead at 10 m/s (object lines only)."""
    from types import SimpleNamespace as Car

    ego = Car(
        position=np.zeros(2),
        velocity=np.array([20.0, 0.0]),
        heading=0.0,
        speed=20.0,
        LENGTH=5.0,
        WIDTH=2.0,
    )
    car = Car(
        position=np.array([gap, 0.0]),
        velocity=np.array([10.0, 0.0]),
        heading=0.0,
        speed=10.0,
        LENGTH=5.0,
        WIDTH=2.0,
    )
    road = Car(vehicles=[ego, car])
    return Car(vehicle=ego, road=road, unwrapped=Car(vehicle=ego, road=road))


def test_objects_risk_reads_the_live_scene_as_a_label_file_holds_it(tmp_path):
    """Known answer: unsafe iff the car ahead is closer than 15 m, whatever the controls. The
    learner with the objects intervenes 8 m behind it and not 40 m behind; the live features are
    those the collector's label file of the same scene gives."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    from lit_safety.data.matching import control_history
    from lit_safety.data.objects import frame_objects
    from lit_safety.data.views import object_lines
    from lit_safety.filter.risk_baselines import RiskBaseline, scene_objects

    near, far = _road_with_car_ahead(8.0), _road_with_car_ahead(40.0)
    label = tmp_path / "s_000.txt"  # as data.highway writes a frame: the control, then the objects
    label.write_text("1.00000 0.00000\n" + "\n".join(object_lines(near.vehicle, near.road)) + "\n")
    assert frame_objects(label, 8).tolist() == pytest.approx(scene_objects(near).tolist())
    assert scene_objects(near)[1] == pytest.approx(8.0 / 50) and scene_objects(near)[3] == -0.5

    rng = np.random.default_rng(0)
    gaps = rng.uniform(3, 50, 600)
    controls = np.c_[rng.uniform(-4, 4, 600), rng.uniform(-0.1, 0.1, 600)]
    x = np.c_[
        control_history(controls, np.arange(600)),
        np.stack([scene_objects(_road_with_car_ahead(g)) for g in gaps]),
    ]
    model = HistGradientBoostingClassifier(random_state=0).fit(x, gaps < 15)
    policy = RiskBaseline(model, model.predict_proba(x)[:, 1], rate=0.5, objects=True)
    policy.reset(0)
    u_ref = np.array([1.0, 0.0])
    assert policy.act(near, None, u_ref, True).intervened
    assert not policy.act(far, None, u_ref, True).intervened
    recover = RiskBaseline(
        model, model.predict_proba(x)[:, 1], rate=0.5, correction="recovery", objects=True
    )
    recover.reset(0)
    assert recover.correction == "recovery" and not recover.act(far, None, u_ref, True).intervened


def test_objects_risk_fits_on_a_datasets_label_files_where_the_objects_decide(tmp_path):
    """Known answer on disk: a dataset whose frames are unsafe iff the car in the label file is
    closer than 6 m ahead, at random over the frames. objects-risk, fitted from the label files
    as the closed loop fits it, tells them apart; the controls alone cannot."""
    from lit_safety.filter.risk_baselines import fit_risk_baseline, risk_baseline_data
    from tests.fake_deepaccident import make_fake_with_gaps

    root = make_fake_with_gaps(tmp_path / "da", frames=100)
    x, unsafe, train = risk_baseline_data(root, "objects-risk")
    assert x.shape[1] == 15 + 41 and unsafe[train].any() and not unsafe[train].all()
    _, risk = fit_risk_baseline(root, kind="objects-risk")
    assert risk[unsafe[train]].min() > risk[~unsafe[train]].max()  # every unsafe frame first
    assert risk_baseline_data(root)[0].shape[1] == 15
    _, control_risk = fit_risk_baseline(root, kind="control-risk")
    gap = control_risk[unsafe[train]].mean() - control_risk[~unsafe[train]].mean()
    assert gap < 0.5 * (risk[unsafe[train]].mean() - risk[~unsafe[train]].mean())


def test_matched_random_braking_hits_its_rate_exactly_on_each_split_with_its_own_stream():
    from lit_safety.filter import policies
    from lit_safety.filter.closed_loop import matched_rates

    # the target's rate on each split: 6 of 40 IND steps, 1 of 10 OOD steps, 7 of 50 in all
    rows = [
        {"split": "ind", "interventions": 4, "steps": 20},
        {"split": "ind", "interventions": 2, "steps": 20},
        {"split": "ood", "interventions": 1, "steps": 10},
    ]
    rates = matched_rates(rows)
    assert rates == {"ind": 0.15, "ood": 0.1, "all": 0.14}
    env, u_ref = _Scene(), np.array([1.0, 0.1])

    def braked(policy, seed, split, steps=40):
        policy.reset(seed, split=split, steps=steps)
        return [policy.act(env, None, u_ref, True).intervened for _ in range(steps)]

    a = policies.RandomBrake(rates, name="random-brake:a")
    b = policies.RandomBrake(rates, name="random-brake:b")
    for seed in range(5):  # exactly round(rate x steps), whatever the seed
        assert sum(braked(a, seed, "ind")) == 6 and sum(braked(a, seed, "ood")) == 4
    assert braked(a, 3, "ind") == braked(a, 3, "ind")  # the same seed, the same steps
    assert braked(a, 3, "ind") != braked(b, 3, "ind")  # another baseline, its own stream
    # a learned baseline's threshold takes the pooled rate; a plain number stays a number
    assert policies.pooled_rate(rates) == 0.14 and policies.pooled_rate(0.2) == 0.2
    assert sum(braked(policies.RandomBrake(0.25, name="r"), 0, "ind")) == 10


def test_matched_random_braking_shares_a_fractional_rate_exactly_among_a_types_episodes():
    from lit_safety.filter import policies

    env, u_ref = _Scene(), np.array([1.0, 0.1])

    def count(policy, seed, **kw):
        policy.reset(seed, split="ind", steps=40, **kw)
        return sum(policy.act(env, None, u_ref, True).intervened for _ in range(40))

    # 0.087 of 40 steps is 3.48 an episode: rounding each episode gave 3 (a rate of 0.075)
    a = policies.RandomBrake({"ind": 0.087}, name="random-brake:a")
    for stype in ("highway", "merge"):
        counts = [count(a, 500 + i, episode=(stype, i)) for i in range(200)]
        assert set(counts) == {3, 4}
        assert abs(sum(counts) - 0.087 * 40 * 200) <= 1  # 696 steps of 8,000: 0.087 exactly
    assert abs(np.mean(counts[:50]) - 3.48) <= 0.02 + 1 / 50
    # hand-computed: q = 2.5 and phase 0.3 give floor(2.8) - floor(0.3) = 2, then 5 - 2 = 3
    assert [policies.braking_count(2.5, i, 0.3) for i in range(4)] == [2, 3, 2, 3]
    # an episode alone is floor(q) or ceil(q) at random, unbiased over seeds
    alone = [count(a, seed) for seed in range(400)]
    assert set(alone) == {3, 4} and abs(np.mean(alone) - 3.48) < 0.08


def test_the_plot_puts_each_matched_baseline_right_after_its_filter():
    from types import SimpleNamespace

    from lit_safety.filter.closed_loop_report import plot_order
    from lit_safety.filter.filter_spec import FilterSpec

    spec = SimpleNamespace(  # unchecked: "lone" matches a filter the spec does not hold
        filters=[
            FilterSpec("none"),
            FilterSpec("rb:a", rate="match:a"),
            FilterSpec("a"),
            FilterSpec("b"),
            FilterSpec("rb:b", rate="match:b"),
            FilterSpec("cr:a", rate="match:a"),
            FilterSpec("lone", rate="match:gone"),  # its target is not in the spec: kept in place
        ]
    )
    assert plot_order(spec) == ["none", "a", "rb:a", "cr:a", "b", "rb:b", "lone"]


def test_filters_that_applied_the_same_controls_share_u_refs_rollouts(monkeypatch):
    """The simulation is deterministic in its seed and the controls applied, so u_ref's rollout
    is run once per distinct history: a filter that brakes once from step 3 runs its own from
    step 4 on, and both episodes are what they are with no sharing."""
    import numpy as np

    from lit_safety.data.collect_config import CollectConfig
    from lit_safety.data.driver import DriverStyle, ReferenceDriver
    from lit_safety.data.simulator import Counterfactual
    from lit_safety.data.views import view_grid
    from lit_safety.filter import closed_loop
    from lit_safety.filter.policy import Policy, brake

    class BrakeOnce(Policy):
        def start(self):
            self.t = 0

        def act(self, env, views, u_ref, ref_safe):
            self.t += 1
            return brake(u_ref) if self.t == 3 else super().act(env, views, u_ref, ref_safe)

    calls = []
    real = closed_loop.rollout
    monkeypatch.setattr(closed_loop, "rollout", lambda *a: calls.append(1) or real(*a))
    cfg, cf, grid = CollectConfig(out="x", vehicles=10), Counterfactual(), view_grid(16)

    def episode(policy, shared):
        rng = np.random.default_rng(5)
        env = cfg.env("highway")
        env.reset(seed=5)
        driver = ReferenceDriver(DriverStyle.sample(rng, 0.8, 0.2), rng, 0.2)
        policy.reset(5)
        stats = closed_loop.run_episode(env, driver, policy, 8, cf, grid, rollouts=shared)
        env.close()
        return {k: v for k, v in stats.items() if not k.endswith("_ms")}

    alone = [episode(Policy(), None), episode(BrakeOnce(), None)]
    assert len(calls) == alone[0]["steps"] + alone[1]["steps"]
    calls.clear()
    shared: dict = {}
    together = [episode(Policy(), shared), episode(BrakeOnce(), shared)]
    assert together == alone
    assert alone[1]["interventions"] == 1 and alone[1]["steps"] == 8
    assert len(calls) == alone[0]["steps"] + (8 - 3)  # steps 1-3 read the first filter's

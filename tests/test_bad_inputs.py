"""Bad input on the command line: exit 2, one message naming the field and what was expected,
no traceback, and nothing written. Each case runs before any data is read or any work starts."""

import re

import pytest
import yaml

from lit_safety.cli import main
from tests.conftest import checksums as folder_checksums


def checksums(root) -> dict[str, str]:
    """The test's files, but the digest cache a read may refresh."""
    return folder_checksums(root, skip=(".image_digests.json",))


TEST_FOLDER: list = []  # the running test's tmp_path: every file a case made before it runs


@pytest.fixture(autouse=True)
def _test_folder(tmp_path):
    TEST_FOLDER[:] = [tmp_path]
    yield
    TEST_FOLDER.clear()


def run(argv, capsys):
    """Run the CLI on a bad input: its exit status and stderr. Every file under the test's
    folder (its dataset, stores, specs) is checksummed before and after: a refusal writes
    nothing and changes nothing."""
    before = checksums(TEST_FOLDER[0])
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert checksums(TEST_FOLDER[0]) == before, f"the refused command changed files: {argv}"
    return e.value.code, err


def spec(tmp_path, name, body) -> str:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(body))
    return str(path)


COLLECT = [
    (["--episodes-per-type", "-3"], "episodes_per_type: expected a number >= 1, got -3"),
    (["--episodes_per_type", "0"], "episodes_per_type"),
    (["--view-size", "0"], "view_size"),
    (["--view-size", "8"], "view_size: expected at least 16 pixels"),
    (["--seconds", "0"], "seconds: expected a number >= 0.2"),
    (["--aggressive-fraction", "1.5"], "aggressive_fraction: expected a fraction in [0, 1]"),
    (["--explore-rate", "-0.1"], "explore_rate"),
    (["--scenario-types", "[highway, nowhere]"], "scenario_types: expected names among highway"),
    (["--workers", "0"], "workers"),
    (["--vehicles", "-1"], "vehicles: expected a number >= 0"),
]


@pytest.mark.parametrize("args, message", COLLECT, ids=[c[1][:30] for c in COLLECT])
def test_collect_refuses_before_writing_anything(tmp_path, capsys, args, message):
    out = tmp_path / "data"
    code, err = run(["collect", "--out", str(out), *args], capsys)
    assert code == 2 and message in err and "collect:" in err
    assert not out.exists()  # no dataset.json left behind to block a later valid collect


TRAIN = [
    (["--max-epochs", "0"], "max_epochs: expected a number >= 1, got 0"),
    (["--batch-size", "0"], "batch_size"),
    (["--backbone", "../../x"], "backbone: expected a name"),
    (["--backbone", "a/b"], "backbone: expected a name"),
    (["--hidden", "[0]"], "hidden[0]: expected a number >= 1"),
    (["--hidden", "[32, -4]"], "hidden[1]"),
    (["--latent", "0"], "latent"),
    (["--lr", "0"], "lr"),
    (["--method", "cbf"], "method: expected a registered method"),
    (["--accelerator", "tpu"], "accelerator: expected one of cpu, gpu, cuda, mps, auto, got 'tpu'"),
]


@pytest.mark.parametrize("args, message", TRAIN, ids=[c[1][:30] for c in TRAIN])
def test_train_refuses_before_reading_data(tmp_path, capsys, args, message):
    code, err = run(
        ["train", "--data", str(tmp_path / "missing"), "--register", "false", *args], capsys
    )
    assert code == 2 and message in err and "command line" in err


def test_train_config_file_with_an_unknown_key_is_named(tmp_path, capsys):
    path = spec(tmp_path, "train.yaml", {"method": "idbf", "learning_rate": 0.1})
    code, err = run(["train", "--config", path, "--register", "false"], capsys)
    assert code == 2 and "train.yaml: unknown key(s) ['learning_rate']" in err


SWEEP = [
    ({"trials": -1, "pool_size": 1}, "trials: expected a number >= 1, got -1"),
    ({"trials": 5, "pool_size": -2}, "pool_size"),
    ({"max_epochs": 0}, "max_epochs"),
    ({"pairs": [{"method": "idbf", "backbone": "../x"}]}, "pairs.backbone: expected a name"),
    ({"accelerator": "tpu"}, "accelerator: expected one of cpu, gpu"),
]


@pytest.mark.parametrize("change, message", SWEEP, ids=[c[1][:30] for c in SWEEP])
def test_sweep_refuses_bad_counts_and_names(tmp_path, capsys, change, message):
    body = {
        "name": "t",
        "data": str(tmp_path),
        "trials": 2,
        "pool_size": 1,
        "pairs": [{"method": "idbf", "backbone": "tiny"}],
        **change,
    }
    code, err = run(["sweep", "run", spec(tmp_path, "s.yaml", body)], capsys)
    assert code == 2 and message in err and "s.yaml" in err


CLOSED_LOOP = [
    ({"episodes_per_seed": 3}, "unknown key(s) ['episodes_per_seed']"),
    ({"filters": [{"name": "m", "aggregation": "median"}]}, "aggregation 'median' is not one of"),
    (
        {"filters": [{"name": "m", "aggregation": "majority", "weight": 1}]},
        "unknown key(s) ['weight']",
    ),
    ({"scenario_types": {"ood": ["twoway"]}}, "scenario_types.ood: unknown ['twoway']"),
    (
        {"filters": [{"name": "r", "aggregation": "random-brake", "rate": "match:ghost"}]},
        "names no filter",
    ),
    (
        {
            "filters": [
                {"name": "c", "aggregation": "objects-risk", "rate": "match:r"},
                {"name": "r", "aggregation": "random-brake", "rate": "match:c"},
            ]
        },
        "filter c: rate match:r names a filter whose own rate is matched",
    ),
    (
        {"filters": [{"name": "c", "aggregation": "control-risk", "correction": "qp"}]},
        "filter c: correction: expected one of ['brake', 'recovery', 'recovery-brake']",
    ),
    (
        {"filters": [{"name": "m", "aggregation": "average", "margin": "low", "members": []}]},
        "filter m: margin: expected a number",
    ),
    (
        {
            "filters": [
                {"name": "m", "aggregation": "majority", "margin": "rate:1.5", "members": []}
            ]
        },
        "filter m: margin: expected a number (rows ask a·u + b >= margin), or rate:q with 0 < q < "
        "1",
    ),
    (
        {
            "filters": [
                {
                    "name": "e",
                    "ensemble": {"model": "ensemble-x", "alias": "a"},
                    "margin": "rate:0.1",
                }
            ]
        },
        "filter e: margin rate:0.1 is read from the members' training frames; it needs members",
    ),
    (
        {
            "filters": [
                {"name": "m", "aggregation": "average", "correction": "swerve", "members": []}
            ]
        },
        "filter m: correction: expected one of ['qp', 'brake', 'recovery', 'recovery-brake']",
    ),
    (
        {"filters": [{"name": "r", "aggregation": "random-brake", "correction": "qp"}]},
        "filter r: correction: expected one of ['brake', 'recovery', 'recovery-brake']",
    ),
    (
        {"filters": [{"name": "o", "aggregation": "oracle", "correction": "brake"}]},
        "filter o: correction: expected no correction on oracle",
    ),
    (
        {"filters": [{"name": "m", "aggregation": "random-brake", "horizon_s": 2.0}]},
        "filter m: horizon_s: expected a positive number of seconds, on an oracle",
    ),
    (
        {"filters": [{"name": "r", "aggregation": "random-brake", "rate": 1.5}]},
        "filter r: rate: expected a share of steps in [0, 1], or match:F",
    ),
    (
        {"filters": [{"name": "r", "aggregation": "random-brake", "rate": "often"}]},
        "filter r: rate: expected a share of steps in [0, 1]",
    ),
    (
        {"filters": [{"name": "m", "aggregation": "average", "members": [], "solver": "gurobi"}]},
        "filter m: solver: expected one of",
    ),
    (
        {"filters": [{"name": "m", "aggregation": "average", "members": [], "fallback": "swerve"}]},
        "filter m: fallback: expected one of ('brake', 'keep-steering', 'corner')",
    ),
    (
        {"filters": [{"name": "m", "aggregation": "average", "members": [], "metric": "l1"}]},
        "filter m: metric: expected one of ('box', 'euclidean', 'longitudinal')",
    ),
    ({"metric": "l1"}, "cl.yaml: metric: expected one of"),
    ({"fallback": "swerve"}, "cl.yaml: fallback: expected one of"),
    (
        {"filters": [{"name": "a", "aggregation": "no-accel"}, {"name": "a"}]},
        "filters: each name once; named twice: ['a']",
    ),
    ({"filters": [{"aggregation": "no-accel"}]}, "filters: name: expected a name for each filter"),
    ({"filters": ["none"]}, "filters: expected a mapping per filter, got 'none'"),
    ({"filters": {"none": {}}}, "filters: expected list[mapping], got {'none': {}}"),
    ({"scenario_types": {"ind": None}}, "scenario_types: expected dict[str, list[str]]"),
    (
        {"filters": [{"name": "c", "aggregation": "consensus", "members": [], "consensus": [1]}]},
        "filter c: consensus must be {m1: key, m2: key",
    ),
    (
        {"filters": [{"name": "e", "ensemble": {"model": "e", "alias": "a", "pool": "p"}}]},
        "filter e: ensemble must be {model: ensemble-<spec>, alias: A}",
    ),
    (
        {"filters": [{"name": "e", "calibration": {"rate": 0.1}}]},
        "filter e: unknown key(s) ['calibration']",
    ),
]


@pytest.mark.parametrize("change, message", CLOSED_LOOP, ids=[c[1][:30] for c in CLOSED_LOOP])
def test_closed_loop_refuses_a_bad_spec_before_any_episode(tmp_path, capsys, change, message):
    body = {
        "name": "t",
        "data": str(tmp_path),
        "filters": [{"name": "none", "aggregation": "none"}],
        **change,
    }
    code, err = run(["closed-loop", "--spec", spec(tmp_path, "cl.yaml", body)], capsys)
    assert code == 2 and message in err and "cl.yaml" in err


def test_a_misspelt_ood_town_is_named_not_dropped(fake_root, capsys):
    from lit_safety.data.embedding import embed
    from lit_safety.data.scenarios import read_scenarios
    from tests.conftest import TinyBackbone

    root, _ = fake_root
    embed(read_scenarios(root), TinyBackbone(), progress=False, workers=0)
    code, err = run(
        ["data", "--data", str(root), "--backbones", "[tiny]", "--ood-towns", "[Town_02]"], capsys
    )
    assert (
        code == 2
        and "ood_towns ['Town_02'] are not towns of this dataset" in err
        and "Town02" in err
    )


def test_an_unreachable_tracking_server_fails_fast(monkeypatch, capsys):
    import os
    import time

    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")  # nothing listens there
    t = time.perf_counter()
    code, err = run(["members", "list"], capsys)
    assert code == 2 and time.perf_counter() - t < 60  # MLflow's own retries take minutes
    assert "http://127.0.0.1:9 cannot be reached" in err
    assert "MLFLOW_HTTP_REQUEST_MAX_RETRIES" not in os.environ  # later requests keep MLflow's


def test_the_first_contact_retries_twice_soon_and_later_requests_keep_mlflows_settings(
    monkeypatch,
):
    """What the first request to a tracking server runs under: 2 retries, 2 s apart at most, of
    10 s each; a value the user set stays; afterwards MLflow's own settings are back."""
    import os

    from mlflow import MlflowClient

    from lit_safety import members

    names = [f"MLFLOW_HTTP_REQUEST_{k}" for k in ("MAX_RETRIES", "TIMEOUT", "BACKOFF_FACTOR")]
    names.append("MLFLOW_HTTP_REQUEST_BACKOFF_JITTER")
    seen = {}

    def first_request(self, *args, **kwargs):
        seen.update({k: os.environ.get(k) for k in names})
        raise ConnectionError("refused")

    monkeypatch.setattr(MlflowClient, "search_experiments", first_request)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "3")  # the user's own
    with pytest.raises(members.RegistryUnavailable, match="cannot be reached"):
        members.client()
    assert seen == dict(zip(names, ["2", "3", "1", "0"], strict=True))
    assert [k for k in names if k in os.environ] == ["MLFLOW_HTTP_REQUEST_TIMEOUT"]


@pytest.mark.parametrize(
    "command",
    [
        ["sweep", "run"],
        ["ensembles", "--spec"],
        ["closed-loop", "--spec"],
        ["closed-loop", "--filter"],
    ],
)
def test_a_missing_or_broken_spec_file_is_named(tmp_path, capsys, command):
    code, err = run([*command, str(tmp_path / "missing.yaml")], capsys)
    assert code == 2 and "missing.yaml: no such file" in err
    broken = tmp_path / "broken.yaml"
    broken.write_text("name: [unclosed\n")
    code, err = run([*command, str(broken)], capsys)
    assert code == 2 and "broken.yaml: not valid YAML" in err


MORE_SPECS = [
    (["ensembles", "--spec"], {"name": "e", "data": "d", "pools": "p"}, "unknown key(s) ['pools']"),
    (["ensembles", "--spec"], ["not", "a", "mapping"], "expected a mapping"),
    (["sweep", "run"], {"name": "t", "data": "d", "epochs": 3}, "unknown key(s) ['epochs']"),
    (
        ["sweep", "run"],
        {
            "name": "t",
            "data": "d",
            "pairs": [{"method": "idbf", "backbone": "tiny"}],
            "search": {"lr": {"low": 1e-2, "high": 1e-3}},
        },
        "low < high",
    ),
    (["closed-loop", "--filter"], "just a string", "expected a mapping"),
    (["train", "--register", "false", "--config"], [1, 2], "expected a mapping"),
]


@pytest.mark.parametrize("command, body, message", MORE_SPECS, ids=[c[2][:30] for c in MORE_SPECS])
def test_spec_files_of_the_wrong_shape_are_named(
    tmp_path, tracking, capsys, command, body, message
):
    path = spec(tmp_path, "f.yaml", body)
    code, err = run([*command, path], capsys)
    assert code == 2 and message in err and "f.yaml" in err


RANGES = [
    (["demo", "--config"], {"test_episodes": 0}, "test_episodes: expected a number >= 1, got 0"),
    (
        ["demo", "--config"],
        {"ood_towns": ["u_turn"]},
        "ood_towns: expected scenario types of the demo",
    ),
    (["demo", "--config"], {"sweep": "sweeps/none.yaml"}, "sweep: expected an existing spec file"),
    (
        ["closed-loop", "--filter"],
        {"name": "t", "data": "d", "episodes": 0},
        "episodes: expected a number >= 1",
    ),
    (
        ["closed-loop", "--filter"],
        {"name": "t", "data": "d", "stall_fraction": 2},
        "stall_fraction",
    ),
]


@pytest.mark.parametrize("command, body, message", RANGES, ids=[c[2][:30] for c in RANGES])
def test_demo_and_closed_loop_values_out_of_range(tmp_path, capsys, command, body, message):
    code, err = run([*command, spec(tmp_path, "f.yaml", body)], capsys)
    assert code == 2 and message in err


def test_pretraining_refuses_a_negative_objects_weight(tmp_path, capsys):
    out = tmp_path / "ae.safetensors"
    code, err = run(
        ["pretrain-backbone", "--data", str(tmp_path), "--objects_weight", "-1", "--out", str(out)],
        capsys,
    )
    assert code == 2 and "objects_weight: expected a number >= 0, got -1" in err
    assert not out.exists()


def test_control_risk_needs_per_frame_labels_and_says_so_before_any_episode(
    fake_root, tmp_path, capsys
):
    root, _ = fake_root  # DeepAccident's segment lists: no per-frame action labels
    body = {
        "name": "t",
        "data": str(root),
        "reports": str(tmp_path / "r"),
        "filters": [{"name": "cr", "aggregation": "control-risk", "rate": 0.2}],
    }
    code, err = run(["closed-loop", "--filter", spec(tmp_path, "cl.yaml", body)], capsys)
    assert code == 2 and "control-risk needs per-frame action labels" in err and str(root) in err
    assert not (tmp_path / "r").exists()


def test_a_short_object_line_names_the_label_file_and_its_line(tmp_path):
    from lit_safety.data.labels import DataError
    from lit_safety.data.objects import frame_objects

    label = tmp_path / "s_000.txt"
    label.write_text("1.0 0.0\ncar 0 0 0 4.5 2.0 1.5 0 3.0 0 -100 0 1\ncar 4.0 0.5 0\n")
    with pytest.raises(DataError, match=rf"{label}:3: expected 'cls x y z l w h yaw vx vy id"):
        frame_objects(label, 8)


def _embedded(fake_root, *names):
    """The fake dataset with a tiny store per name (each made by a backbone of that name)."""
    from lit_safety.data.embedding import embed
    from lit_safety.data.scenarios import read_scenarios
    from tests.conftest import TinyBackbone

    root, _ = fake_root
    for name in names:
        embed(read_scenarios(root), TinyBackbone(name), progress=False, workers=0)
    return root


def _break_manifest(store, text):
    (store / "manifest.json").write_text(text)


def _truncate_array(store, _):
    path = store / "embeddings.npy"
    path.write_bytes(path.read_bytes()[:-64])


def _object_array(store, _):
    import numpy as np

    np.save(store / "embeddings.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)


def _drop_index(store, _):
    (store / "frames.parquet").unlink()


def _halve_index(store, _):
    path = store / "frames.parquet"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _reorder_index(store, _):
    import pandas as pd

    index = pd.read_parquet(store / "frames.parquet")
    index.iloc[::-1].to_parquet(store / "frames.parquet", index=False)


STORE_DAMAGE = [
    (_drop_index, None, "frames.parquet: missing; run `lit-safety embed` again"),
    (_halve_index, None, "frames.parquet: not a readable frame index"),
    (
        _reorder_index,
        None,
        "frames.parquet: its 120 rows are not the dataset's 120 frames in order",
    ),
    (_break_manifest, "{not json", "manifest.json: not valid JSON"),
    (_break_manifest, "[1, 2]", "manifest.json: expected a JSON mapping, got a list"),
    (_break_manifest, '{"format": 1}', "manifest.json: missing key(s)"),
    (_truncate_array, None, "embeddings.npy: not a readable float16 array"),
    (_object_array, None, "embeddings.npy: not a readable float16 array"),
]


@pytest.mark.parametrize("damage, arg, message", STORE_DAMAGE, ids=[m for _, _, m in STORE_DAMAGE])
def test_a_damaged_store_is_named_not_a_traceback(fake_root, capsys, damage, arg, message):
    root = _embedded(fake_root, "tiny")
    damage(root / "embeddings" / "tiny", arg)
    code, err = run(["data", "--data", str(root), "--backbones", "[tiny]"], capsys)
    assert code == 2 and message in err, err  # and, as every case, nothing was touched


@pytest.mark.parametrize(
    "text, message",
    [
        ("{half", "progress.json: not valid JSON"),
        ('{"key": {}, "done": "many"}', "progress.json: expected {key: mapping, done: frames"),
        ("[3]", "progress.json: expected a JSON mapping"),
    ],
)
def test_a_damaged_progress_record_is_named_not_a_silent_restart(
    fake_root, monkeypatch, text, message
):
    from lit_safety.data import embedding
    from lit_safety.data.embedding import embed
    from lit_safety.data.labels import DataError
    from lit_safety.data.scenarios import read_scenarios
    from tests.conftest import TinyBackbone

    with monkeypatch.context() as m:  # a pass killed before it finished: layout and progress
        m.setattr(embedding, "_finish", lambda *args: None)
        root = _embedded(fake_root, "tiny")
    store = root / "embeddings" / "tiny"
    assert (store / "layout.json").exists() and not (store / "manifest.json").exists()
    (store / "progress.json").write_text(text)
    with pytest.raises(DataError, match=re.escape(message)):
        embed(read_scenarios(root), TinyBackbone("tiny"), progress=False, workers=0)
    assert (store / "progress.json").read_text() == text


def test_data_verify_finds_an_image_changed_in_place_and_the_stores_it_leaves_stale(
    fake_root, capsys
):
    """One byte of a JPEG changed with its size and mtime kept: the cached digests miss it,
    ``data --verify`` reads every image again and names it and the store it invalidates."""
    import os

    root = _embedded(fake_root, "tiny")
    image = sorted(root.rglob("*.jpg"))[3]
    stat = image.stat()
    data = bytearray(image.read_bytes())
    data[-10] ^= 0xFF
    image.write_bytes(bytes(data))
    os.utime(image, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    main(["data", "--data", str(root), "--backbones", "[tiny]"])  # the size/mtime cache misses it
    code, err = run(["data", "--data", str(root), "--verify", "true"], capsys)
    rel = str(image.relative_to(root))
    assert code == 2 and "1 image(s) changed in place" in err and rel in err, err
    assert "stale stores: tiny" in err
    code, err = run(["data", "--data", str(root), "--backbones", "[tiny]"], capsys)
    assert code == 2 and "made from dataset hash" in err  # the store is stale from now on


def test_a_store_copied_into_another_backbones_folder_is_refused(fake_root, capsys):
    import shutil

    root = _embedded(fake_root, "tiny", "tiny2")
    shutil.rmtree(root / "embeddings" / "tiny2")
    shutil.copytree(root / "embeddings" / "tiny", root / "embeddings" / "tiny2")
    code, err = run(["data", "--data", str(root), "--backbones", "[tiny2]"], capsys)
    assert code == 2 and "backbone 'tiny', but it is read as the 'tiny2' store" in err, err


@pytest.mark.parametrize(
    "text, message",
    [("{oops", "dataset.json: not valid JSON"), ("[1]", "dataset.json: expected a JSON mapping")],
)
def test_a_malformed_dataset_json_is_named(fake_root, capsys, text, message):
    root, _ = fake_root
    (root / "dataset.json").write_text(text)
    code, err = run(["data", "--data", str(root), "--backbones", "[tiny]"], capsys)
    assert code == 2 and message in err, err


MORE = [
    (["collect", "--out", "OUT", "--seed", "-1"], "seed: expected a number >= 0, got -1"),
    (["collect", "--out", "AFILE"], "out: expected a folder to collect into (this path is a file)"),
    (
        ["embed", "--data", "DATA", "--backbone", "[]"],
        "backbone: expected at least one backbone name",
    ),
    (
        ["embed", "--data", "DATA", "--backbone", "tiny", "--batch-frames", "0"],
        "batch_frames: expected a number >= 1",
    ),
    (
        ["embed", "--data", "DATA", "--backbone", "tiny", "--workers", "-1"],
        "workers: expected a number >= 0",
    ),
    (
        ["embed", "--data", "DATA", "--backbone", "random-vit", "--weights", "w.pt"],
        "random-vit: weights: expected none",
    ),
    (
        ["pretrain-backbone", "--data", "DATA", "--epochs", "0", "--out", "OUT/w.safetensors"],
        "epochs: expected a number >= 1, got 0",
    ),
    (
        ["pretrain-backbone", "--data", "DATA", "--max-frames", "0", "--out", "OUT/w.safetensors"],
        "max_frames: expected a number >= 1",
    ),
]


@pytest.mark.parametrize("argv, message", MORE, ids=[m[:40] for _, m in MORE])
def test_values_that_would_do_nothing_or_crash_are_refused(
    fake_root, tmp_path, capsys, argv, message
):
    root, _ = fake_root
    (tmp_path / "afile").write_text("not a folder")
    where = {"OUT": str(tmp_path / "out"), "AFILE": str(tmp_path / "afile"), "DATA": str(root)}
    argv = [
        a.replace("OUT", where["OUT"]) if a.startswith("OUT") else where.get(a, a) for a in argv
    ]
    code, err = run(argv, capsys)
    assert code == 2 and message in err, err
    assert not (tmp_path / "out").exists()  # nothing written


def test_a_counterfactual_label_file_that_labels_a_frame_twice_is_refused(tmp_path):
    from lit_safety.data.labels import DataError
    from lit_safety.data.segments import _read_counterfactual

    path = tmp_path / "s.txt"
    path.write_text("0 1 1 none\n1 1 1 none\n0 0 1 collision\n")
    with pytest.raises(DataError, match=r"s.txt:3: frame 0 is labelled again, differently"):
        _read_counterfactual(path, [0, 1])
    path.write_text("0 1 1 none\n0 1 1 none\n1 1 1 none\n")  # the same label twice: harmless
    assert _read_counterfactual(path, [0, 1]).all()


NAMED = [
    (
        ["sweep", "run"],
        {
            "name": "../escape",
            "data": "d",
            "trials": 1,
            "pool_size": 1,
            "pairs": [{"method": "idbf", "backbone": "tiny"}],
        },
    ),
    (
        ["ensembles", "--spec"],
        {"name": "a/b", "data": "d", "pool": "p", "methods": ["idbf"], "backbones": ["tiny"]},
    ),
    (["closed-loop", "--spec"], {"name": "..", "data": "d", "filters": [{"name": "none"}]}),
]


@pytest.mark.parametrize("command, body", NAMED, ids=[c[0] for c, _ in NAMED])
def test_a_spec_name_that_would_become_a_path_outside_its_folder_is_refused(
    tmp_path, capsys, command, body
):
    code, err = run([*command, spec(tmp_path, "s.yaml", body)], capsys)
    assert code == 2 and "name: expected a name of letters, digits" in err and "s.yaml" in err, err
    assert not (tmp_path.parent / "escape.db").exists()

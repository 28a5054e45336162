import logging
import os
import subprocess
import sys
import warnings

import pytest

from lit_safety.cli import main
from lit_safety.data.embedding import embed
from lit_safety.data.scenarios import read_scenarios
from tests.conftest import TinyBackbone


def test_every_subcommand_has_help():
    for cmd in ("collect", "pretrain-backbone", "embed", "data", "train", "backbones"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0


def test_console_script_runs():
    out = subprocess.run(
        [sys.executable, "-m", "lit_safety.cli", "backbones"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "vc1-vitb" in out.stdout


def test_train_then_list_members(fake_root, tracking, tmp_path, capsys):
    """A member is trained, registered and listed; its training prints no library noise (a
    sweep's log had two lines of it per member: MLflow's note on each saved model, and torch's
    deprecation of a class that Lightning builds for every data loader)."""
    root, _ = fake_root
    embed(read_scenarios(root), TinyBackbone(), progress=False, workers=0)
    main(["data", "--data", str(root), "--backbones", "[tiny]"])
    assert "Town02" in capsys.readouterr().out
    notes = []
    handler = logging.Handler()
    handler.emit = notes.append
    logging.getLogger("mlflow.pyfunc").addHandler(handler)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # each warning, however often it was shown before
        train_tiny_dh(root, tmp_path)
    logging.getLogger("mlflow.pyfunc").removeHandler(handler)
    noise = ("LeafSpec", "Validating input example")
    shown = [str(w.message) for w in caught] + [r.getMessage() for r in notes]
    assert not [m for m in shown if any(n in m for n in noise)], shown
    assert "registered as dh-tiny version 1" in capsys.readouterr().out
    main(["members", "list"])
    out = capsys.readouterr().out
    assert "dh-tiny" in out and "tiny" in out
    assert "dataset" in out and str(root) in out  # which data each member was trained on


def train_tiny_dh(root, tmp_path):
    main(
        [
            "train",
            "--method",
            "dh",
            "--backbone",
            "tiny",
            "--data",
            str(root),
            "--max-epochs",
            "1",
            "--gamma-neg",
            "3",
            "--progress",
            "false",
            "--out",
            str(tmp_path / "m"),
        ]
    )


def test_data_counts_the_datamodules_splits_without_lightning(fake_root, tmp_path, capsys):
    """`lit-safety data` prints the splits that training uses, without importing Lightning or
    reading an embedding into memory."""
    from lit_safety.data.datamodule import SafetyDataModule

    root, _ = fake_root
    embed(read_scenarios(root), TinyBackbone(), progress=False, workers=0)
    main(["data", "--data", str(root), "--backbones", "[tiny]"])
    out = capsys.readouterr().out
    dm = SafetyDataModule(str(root), backbones=["tiny"])
    dm.setup()
    assert dm.summary().to_string() in out and "train" in out and "test" in out
    assert f"backbones: {dm.embed_dims}" in out
    code = (
        "import sys; from lit_safety.cli import main; "
        f"main(['data', '--data', {str(root)!r}, '--backbones', '[tiny]']); "
        "assert 'lightning' not in sys.modules, 'lightning imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120, capture_output=True)


def test_yaml_config_with_an_unknown_key_fails_clearly(tmp_path, capsys):
    cfg = tmp_path / "member.yaml"
    cfg.write_text("method: sablas\nlr: 0.01\nlearning_rate: 0.1\n")
    with pytest.raises(SystemExit) as e:
        main(["train", "--config", str(cfg)])
    assert e.value.code == 2
    assert "member.yaml: unknown key(s) ['learning_rate']" in capsys.readouterr().err


def test_missing_dataset_fails_clearly(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["embed", "--data", str(tmp_path / "nope"), "--backbone", "random-vit"])
    assert "dataset folder does not exist" in capsys.readouterr().err


def test_config_file_and_flags_compose_and_print(tmp_path, capsys):
    cfg = tmp_path / "member.yaml"
    cfg.write_text("method: sablas\nseed: 7\nlr: 0.01\nood_towns: [Town05]\n")
    with pytest.raises(SystemExit) as e:
        main(
            ["train", "--config", str(cfg), "--seed", "9", "--hidden", "32", "16", "--print_config"]
        )
    assert e.value.code == 0
    import yaml

    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["method"] == "sablas" and printed["lr"] == 0.01  # from the file
    assert printed["seed"] == 9 and printed["hidden"] == [32, 16]  # the flags win
    assert printed["ood_towns"] == ["Town05"] and printed["max_epochs"] == 15  # the default


def test_flags_keep_their_dashed_and_word_list_spellings():
    from lit_safety.cli import normalise_argv

    argv = ["train", "--max-epochs", "3", "--ood-towns", "a", "b", "--no-register", "--quiet"]
    assert normalise_argv(argv) == [
        "train",
        "--max_epochs",
        "3",
        "--ood_towns",
        "[a, b]",
        "--register",
        "false",
        "--progress",
        "false",
    ]
    assert normalise_argv(["ensembles", "--spec", "s.yaml", "--dry-run"])[-2:] == [
        "--dry_run",
        "true",
    ]
    assert normalise_argv(["embed", "--backbone", "[x, y]"])[-1] == "[x, y]"


def test_help_does_not_load_every_command():
    code = (
        "import sys; from lit_safety.cli import build_parser; build_parser('data'); "
        "print(sorted(m for m in ('lightning', 'optuna', 'highway_env', 'lit_safety.demo') if m "
        "in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"  # only a command that trains pays for Lightning


@pytest.mark.parametrize("setting, client", [(None, False), ("false", True)])
def test_mlflow_telemetry_is_off_unless_the_user_turns_it_on(setting, client):
    # a clean environment: MLflow itself turns telemetry off under pytest or CI
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTEST_CURRENT_TEST", "CI", "MLFLOW_DISABLE_TELEMETRY")
    }
    if setting is not None:
        env["MLFLOW_DISABLE_TELEMETRY"] = setting
    code = (
        "import lit_safety, mlflow; from mlflow.telemetry import get_telemetry_client; "
        "print(get_telemetry_client() is not None)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout.strip() == str(client)


def test_a_moved_checkouts_tracking_store_is_named_then_relocated(
    tmp_path, monkeypatch, migrated_mlflow_db, capsys
):
    """A copied checkout's mlruns/ names the old folder for every artifact: a command refuses
    it (exit 2, naming both folders) until ``members relocate`` rewrites the stored paths."""
    import shutil

    from lit_safety import members
    from tests.conftest import private_tracking_store

    old = tmp_path / "old" / "mlruns"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", private_tracking_store(old, migrated_mlflow_db))
    exp = members.experiment_id("members")
    run = members.client().create_run(exp)
    new = tmp_path / "new" / "mlruns"
    shutil.copytree(old, new)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{new / 'mlflow.db'}")
    members._READY.clear()
    with pytest.raises(SystemExit) as e:
        main(["members", "list"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"made in {old}" in err and "members relocate" in err, err
    main(["members", "relocate"])
    assert f"moved from {old} to {new}" in capsys.readouterr().out
    members._READY.clear()
    c = members.client()  # accepted now, and every path names the new folder
    assert c.get_experiment(exp).artifact_location == (new / "artifacts").as_uri()
    assert c.get_run(run.info.run_id).info.artifact_uri.startswith((new / "artifacts").as_uri())
    main(["members", "relocate"])
    assert "already names this folder" in capsys.readouterr().out


def test_make_remakes_the_venv_of_a_moved_checkout(tmp_path):
    """The venv's scripts name the folder they were made in: after a move, make says so and
    makes the venv again (here only its parse runs: ``make help``)."""
    import shutil
    from pathlib import Path

    shutil.copy(Path(__file__).resolve().parents[1] / "Makefile", tmp_path / "Makefile")
    (tmp_path / ".venv").mkdir()
    (tmp_path / ".venv" / ".location").write_text("/where/it/was\n")
    out = subprocess.run(["make", "help"], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0 and "set up in /where/it/was" in out.stderr, out.stderr
    assert "members relocate" in out.stderr and not (tmp_path / ".venv").exists()
    (tmp_path / ".venv").mkdir()
    (tmp_path / ".venv" / ".location").write_text(f"{tmp_path}\n")  # not moved: kept
    out = subprocess.run(["make", "help"], cwd=tmp_path, capture_output=True, text=True)
    assert "set up in" not in out.stderr and (tmp_path / ".venv").exists()

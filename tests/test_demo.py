import json
import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

from lit_safety.demo import DemoConfig, run_demo

QUIET = dict(log=lambda *a, **k: None)


def _read(path):
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:  # caught between write and rename of a temporary
        return {}


def run_notebook(report, tracking_uri):
    """The analysis notebook runs top to bottom on this study."""
    from pathlib import Path

    import nbformat
    from nbclient import NotebookClient

    folder = Path(__file__).parent.parent / "notebooks"
    nb = nbformat.read(folder / "analysis.ipynb", as_version=4)
    os.environ["LIT_SAFETY_REPORT"] = str(report)
    try:  # started in notebooks/, Jupyter's default: the notebook finds the repository root
        NotebookClient(
            nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(folder)}}
        ).execute()
    finally:
        os.environ.pop("LIT_SAFETY_REPORT")
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 3  # the report's plots
    assert not (folder / "mlruns").exists()
    assert any("Weighted averaging" in str(o.get("data", {})) for o in outputs)
    # a registered ensemble, loaded by alias through MLflow's pyfunc, filtered a batch
    assert any(
        "ensemble-demo@" in o.get("text", "") and "'status'" in o.get("text", "") for o in outputs
    )


def readme_snippet(name: str) -> str:
    """The python block after ``<!-- snippet: NAME`` in the README."""
    from pathlib import Path

    text = (Path(__file__).parent.parent / "README.md").read_text()
    after = text.split(f"<!-- snippet: {name}", 1)[1]
    return after.split("```python\n", 1)[1].split("```", 1)[0]


def run_wrapper_snippet(data, capsys):
    """The README's gymnasium snippet, on this study's data: it runs, and prints 5 steps whose
    controls lie in the filter's box and whose actions lie in highway-env's [-1, 1]."""
    code = readme_snippet("wrapper")
    assert 'data = "data/highway-demo"' in code
    namespace = {}
    exec(code.replace('data = "data/highway-demo"', f"data = {str(data)!r}"), namespace)
    printed = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert len(printed) >= 5
    info = namespace["info"]
    assert set(info) >= {"u_ref", "u", "intervened", "action", "status", "barrier"}
    assert abs(info["action"]).max() <= 1.0 and abs(info["u"][0]) <= 5.0


def tiny_demo(tmp_path):
    """The demo pipeline at toy size: 2 IND + 1 OOD scenario types, 2 methods x 2 backbones."""
    reports = str(tmp_path / "reports")
    sweep = {
        "name": "demo",
        "data": str(tmp_path / "hw"),
        "ood_towns": ["two-way"],
        "trials": 2,
        "pool_size": 2,
        "max_epochs": 2,
        "batch_size": 16,
        "pruning": False,
        "storage": f"sqlite:///{tmp_path / 'sweep.db'}",
        "grid": {"methods": ["idbf", "dh"], "backbones": ["ae-conv", "random-vit"]},
        "search": {"lr": {"low": 1e-3, "high": 5e-3, "log": True}},
    }
    ens = {
        "name": "demo",
        "data": str(tmp_path / "hw"),
        "ood_towns": ["two-way"],
        "pool": "demo",
        "methods": ["idbf", "dh"],
        "backbones": ["ae-conv", "random-vit"],
        "bootstrap": 20,
        "reports": reports,
        "table2": {"backbone": "ae-conv", "methods": ["idbf"]},
        "references": {"IDBF ground truth": {"model": "idbf-objects", "alias": "reference"}},
        "consensus": {
            "specialized": {
                "m1": {"model": "idbf-random-vit", "pool": "demo"},
                "m2": {"model": "dh-random-vit", "pool": "demo"},
            },
            "non_specialized": {
                "m1": {"model": "idbf-ae-conv", "pool": "demo"},
                "m2": {"model": "dh-ae-conv", "pool": "demo"},
            },
        },
    }
    loop = {
        "name": "demo",
        "data": str(tmp_path / "hw"),
        "reports": reports,
        "episodes": 1,
        "seconds": 1.0,
        "workers": 1,
        "scenario_types": {"ind": ["merge"], "ood": ["two-way"]},
        "filters": [
            {"name": "none", "aggregation": "none"},
            {
                "name": "idbf-average",
                "aggregation": "average",
                "members": [{"model": "idbf-ae-conv", "pool": "demo"}],
            },
        ],
    }
    for name, spec in (("sweep", sweep), ("ens", ens), ("loop", loop)):
        (tmp_path / f"{name}.yaml").write_text(yaml.safe_dump(spec))
    return DemoConfig(
        data=str(tmp_path / "hw"),
        train_episodes=2,
        val_episodes=1,
        test_episodes=1,
        ood_episodes=1,
        seconds=2.0,
        view_size=32,
        scenario_types=["highway", "merge", "two-way"],
        ood_towns=["two-way"],
        pretrain_frames=40,
        pretrain_epochs=1,
        sweep=str(tmp_path / "sweep.yaml"),
        ensembles=str(tmp_path / "ens.yaml"),
        closed_loop=str(tmp_path / "loop.yaml"),
        reference_epochs=2,
        reports=reports,
        workers=1,
    )


def test_tiny_demo_covers_every_stage_and_a_rerun_does_nothing(tmp_path, tracking, capsys):
    cfg = tiny_demo(tmp_path)
    first = run_demo(cfg, **QUIET)
    assert all(first[s] > 0 for s in first)
    report = (tmp_path / "reports" / "demo" / "index.md").read_text()
    for section in (
        "## Data",
        "## Table 1",
        "## Table 2",
        "## Consensus",
        "## The paper's claims",
        "## What vision adds",
        "## Closed loop",
    ):
        assert section in report
    assert "_not produced_" not in report
    assert (
        "control only (gradient boosting)" in report
        and "IDBF ground truth (best on val)" in report
        and "Minimum detectable difference" in report
    )
    second = run_demo(cfg, **QUIET)
    assert all(v == 0 for v in second.values())
    run_notebook(tmp_path / "reports" / "demo", tracking)
    run_wrapper_snippet(tmp_path / "hw", capsys)
    # what each changed input reruns: test_each_changed_input_reruns_its_stage_and_what_follows


def test_each_changed_input_reruns_its_stage_and_what_follows(tmp_path, monkeypatch):
    """The stage graph, each stage's work replaced by a note of its name and its output files:
    cheap enough to change every input in turn (the tiny demo above runs one change for real)."""
    from pathlib import Path

    import lit_safety.demo as demo

    cfg = tiny_demo(tmp_path)
    data, reports, ran = Path(cfg.data), Path(cfg.reports) / "demo", []

    def work(name, *outputs):
        def run(*args):
            ran.append(name)
            for out in outputs:
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_text("{}")

        return run

    for fn, name, outputs in [
        ("_collect", "collect", [data / "dataset.json"]),
        ("_set_aside", "set-aside", []),
        ("_pretrain", "pretrain", [demo.default_path()]),
        ("_embed", "embed", [data / "embeddings" / "made"]),
        ("_sweep", "sweep", []),
        ("_forget_studies", "forget-studies", []),
        ("_reference", "reference", [reports / "reference.json"]),
        ("_ensembles", "ensembles", [reports / "table1.md"]),
        ("_closed_loop", "closed-loop", [reports / "closed_loop.md"]),
        ("_report", "report", [reports / "index.md"]),
    ]:
        monkeypatch.setattr(demo, fn, work(name, *outputs))
    monkeypatch.setattr(demo, "weights_current", lambda cfg, weights: weights.exists())
    monkeypatch.setattr(
        demo, "_stores_current", lambda cfg: (data / "embeddings" / "made").exists()
    )

    def rerun(change=lambda: None):
        ran.clear()
        change()
        run_demo(cfg, **QUIET)
        return list(ran)

    def edit(name):
        return lambda: (tmp_path / f"{name}.yaml").write_text(
            (tmp_path / f"{name}.yaml").read_text() + "# edited\n"
        )

    every = list(demo.STAGES)  # the fakes above bear the stages' names
    assert rerun() == every
    assert rerun() == []
    # a sweep that finished on other inputs starts its studies afresh, then the stages after it
    assert rerun(edit("sweep")) == ["forget-studies", *every[3:]]
    assert rerun(edit("ens")) == every[5:]
    assert rerun(edit("loop")) == every[6:]
    assert rerun(lambda: (reports / "closed_loop.md").unlink()) == ["closed-loop"]  # output lost
    cfg.seconds = 3.0  # other collection settings: the old data set aside, every stage again
    assert rerun() == ["set-aside", *every[:3], "forget-studies", *every[3:]]


def test_a_sweep_that_starts_afresh_deletes_only_its_own_studies(tmp_path):
    import optuna

    from lit_safety.demo import _forget_studies

    cfg = tiny_demo(tmp_path)
    storage = f"sqlite:///{tmp_path / 'sweep.db'}"
    for name in ("demo:idbf-ae-conv", "demo:dh-random-vit", "another:idbf-ae-conv"):
        optuna.create_study(study_name=name, storage=storage).optimize(lambda t: 0.0, n_trials=1)
    _forget_studies(cfg, **QUIET)
    left = {s.study_name for s in optuna.get_all_study_summaries(storage)}
    assert left == {"another:idbf-ae-conv"}


@pytest.mark.slow  # 40 s: two subprocess demos; `make test-all` runs it
def test_killed_demo_resumes_where_it_stopped(tmp_path, tracking):
    cfg = tiny_demo(tmp_path)
    path = tmp_path / "demo.yaml"
    path.write_text(yaml.safe_dump(cfg.__dict__))
    env = {**os.environ, "MLFLOW_TRACKING_URI": tracking}
    cmd = [sys.executable, "-m", "lit_safety.cli", "demo", "--config", str(path)]
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    stamps = tmp_path / "hw.stages.json"
    deadline = time.time() + 300
    while time.time() < deadline and not (
        stamps.exists() and "embed" in json.loads(stamps.read_text())
    ):
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)  # during the sweep
    proc.wait()
    done = json.loads(stamps.read_text())
    assert "collect" in done and "report" not in done
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "[demo] collect: current, skipped" in out.stdout
    assert (tmp_path / "reports" / "demo" / "index.md").exists()


def test_weights_pretrained_on_another_dataset_are_not_current(tmp_path):
    """The weights folder is shared: a file another dataset's pre-training wrote (another clone,
    a script) must send the demo's pretrain stage to run again, not feed its embeddings."""
    from lit_safety.demo import weights_current

    cfg = DemoConfig(data=str(tmp_path / "hw"), pretrain_epochs=5)
    weights = tmp_path / "weights" / "ae-conv.safetensors"
    assert not weights_current(cfg, weights)  # nothing there
    weights.parent.mkdir()
    weights.write_bytes(b"w")
    meta = weights.with_suffix(".json")
    mine = {"dataset": str(tmp_path / "hw"), "epochs": 5, "objects_weight": 1.0}
    meta.write_text(json.dumps(mine))
    assert weights_current(cfg, weights)
    meta.write_text(json.dumps({**mine, "dataset": "/tmp/elsewhere/hw"}))
    assert not weights_current(cfg, weights)
    meta.write_text(json.dumps({**mine, "epochs": 1}))
    assert not weights_current(cfg, weights)
    # reconstruction-only weights (written before the objects' head, whose JSON lacks the key)
    meta.write_text(json.dumps({k: v for k, v in mine.items() if k != "objects_weight"}))
    assert not weights_current(cfg, weights)


def test_a_collection_made_with_other_settings_is_set_aside_not_deleted(tmp_path):
    from lit_safety.demo import _set_aside

    data = tmp_path / "hw"
    data.mkdir()
    (data / "dataset.json").write_text(json.dumps({"settings": {"motion_trail": []}}))
    (data / "keep.txt").write_text("episode")
    _set_aside(data, {"motion_trail": []}, QUIET["log"])  # the same settings: resumed in place
    assert (data / "keep.txt").exists()
    _set_aside(data, {"motion_trail": [0.3, 0.15]}, QUIET["log"])
    assert not data.exists()
    assert (tmp_path / "hw.before-1" / "keep.txt").read_text() == "episode"
    data.mkdir()
    (data / "dataset.json").write_text(json.dumps({"settings": {"seed": 1}}))
    _set_aside(data, {"seed": 2}, QUIET["log"])
    assert (tmp_path / "hw.before-2" / "dataset.json").exists()  # the first one is kept

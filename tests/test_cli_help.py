"""Every flag of every command has a help text, and each command's examples are printed."""

from pathlib import Path

import pytest

from lit_safety.cli import build_parser
from lit_safety.commands import COMMANDS
from lit_safety.help_text import EXAMPLES

ROOT = Path(__file__).resolve().parents[1]

SKIP = {"help", "print_config", "config"}


def flags_of(parser, name, out):
    for action in parser._actions:
        if isinstance(getattr(action, "choices", None), dict) and action.choices:
            for sub_name, sub in action.choices.items():
                flags_of(sub, f"{name} {sub_name}", out)
        elif action.dest not in SKIP:
            out.append((name, action.dest, action.help))


def test_every_flag_of_every_command_has_a_help():
    flags = []
    for command in COMMANDS:
        top = build_parser(command)
        sub = next(a for a in top._actions if isinstance(getattr(a, "choices", None), dict))
        flags_of(sub.choices[command], command, flags)
    assert len(flags) > 100  # every command's parser was walked, train's method flags included
    missing = [(c, f) for c, f, text in flags if not text or text.startswith("(")]
    assert not missing, missing
    by_flag = {(c, f): text for c, f, text in flags}
    assert "camera's projection" in by_flag[("train", "camera_hidden")]
    assert "Optuna storage" in by_flag[("sweep run", "storage")]


def test_method_flags_are_grouped_by_the_methods_that_take_them(capsys):
    parser = build_parser("train")
    sub = next(a for a in parser._actions if isinstance(getattr(a, "choices", None), dict))
    text = sub.choices["train"].format_help()
    assert "ControlAffineCBF hyper-parameters (methods: idbf, sablas)" in text
    assert "DH hyper-parameters (methods: dh, dh-logistic, dh-polytope)" in text
    assert text.index("--alpha ALPHA  ") > text.index("ControlAffineCBF hyper-parameters")
    assert "examples:\n  lit-safety train --method idbf" in text


def test_the_top_level_help_lists_one_example_a_line():
    text = build_parser().format_help()
    for lines in EXAMPLES.values():
        assert f"\n  {lines[0]}\n" in text


def test_train_flags_come_from_a_cache_without_lightning_and_match_the_classes(
    tmp_path, monkeypatch
):
    import json
    import subprocess
    import sys

    from lit_safety import method_flags
    from lit_safety.train import hyperparameter_groups

    monkeypatch.setenv("LIT_SAFETY_CACHE", str(tmp_path))
    first = method_flags.method_flag_groups()  # a miss: read from the classes, then cached
    assert first == hyperparameter_groups()
    (cached,) = tmp_path.glob("method-flags-*.json")
    assert method_flags.method_flag_groups() == first  # a hit: the same flags, types included
    # a hit imports no Lightning: `train --help` answers in well under a second
    code = (
        "import sys; from lit_safety.cli import build_parser; build_parser('train'); "
        "assert 'lightning' not in sys.modules, 'lightning imported'"
    )
    env = {**__import__("os").environ, "LIT_SAFETY_CACHE": str(tmp_path)}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=60)
    # a cache that names a type it cannot spell is not trusted: the classes are read again
    raw = json.loads(cached.read_text())
    raw["groups"][0][1]["lr"][0] = "__import__('os')"
    cached.write_text(json.dumps(raw))
    assert method_flags.method_flag_groups() == first
    # another input (a method file changed) is another cache file
    monkeypatch.setattr(method_flags, "inputs_digest", lambda: "other")
    method_flags.method_flag_groups()
    assert (tmp_path / "method-flags-other.json").exists()


def test_a_sweep_file_is_checked_from_the_cache_and_a_stale_cache_refuses_nothing(
    tmp_path, monkeypatch
):
    """`sweep status` reads the methods' names from the cache (no Lightning); a name that a
    stale cache lacks is looked up in the classes before the file is refused.
    """
    import json
    import subprocess
    import sys

    from lit_safety import method_flags
    from lit_safety.sweep import SweepError, load_spec
    from lit_safety.train import method_hyperparameter_names

    monkeypatch.setenv("LIT_SAFETY_CACHE", str(tmp_path))
    assert method_flags.method_hyperparameters() == method_hyperparameter_names()
    assert "lr" in method_flags.method_hyperparameters()["idbf"]
    assert "backbone" not in method_flags.method_hyperparameters()["idbf"]  # the data's key
    code = (
        "import sys; from lit_safety.sweep import load_spec, sweep_status; "
        f"load_spec({str(ROOT / 'sweeps' / 'demo.yaml')!r}); "
        "assert 'lightning' not in sys.modules and 'torch' not in sys.modules, sys.modules"
    )
    env = {**__import__("os").environ, "LIT_SAFETY_CACHE": str(tmp_path)}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=60)
    # a cache from before a method gained `latent` and before `dh` existed: the file still loads
    (cached,) = tmp_path.glob("method-flags-*.json")
    raw = json.loads(cached.read_text())
    raw["methods"] = {"idbf": ["lr"]}
    cached.write_text(json.dumps(raw))
    assert load_spec(ROOT / "sweeps" / "demo.yaml").search["latent"] == {"choices": [16, 32]}
    spec = tmp_path / "bad.yaml"
    spec.write_text("name: bad\npairs: [{method: idbf, backbone: b}]\nsearch: {lrr: 0.1}\n")
    with pytest.raises(SweepError, match=r"unknown hyper-parameter\(s\) \['lrr'\]; known: .*'lr'"):
        load_spec(spec)
    spec.write_text("name: bad\npairs: [{method: idbff, backbone: b}]\n")
    with pytest.raises(SweepError, match=r"unknown method 'idbff'; known: \[.*'dh'.*'idbf'"):
        load_spec(spec)


def test_every_key_of_every_spec_file_has_a_help():
    """The docs' spec reference lists each key with its help (docs/hooks.py): none is blank."""
    import importlib
    from dataclasses import fields

    from lit_safety.help_text import SPEC_FILES, field_help

    assert len(SPEC_FILES) >= 7
    for where in SPEC_FILES.values():
        module, _, name = where.partition(":")
        cls = getattr(importlib.import_module(module), name)
        helps = field_help(cls)
        blank = [f.name for f in fields(cls) if f.name != "source" and not helps.get(f.name)]
        assert not blank, f"{name}: keys without a help comment: {blank}"

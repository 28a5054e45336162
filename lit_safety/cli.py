"""The ``lit-safety`` command line, generated from the config dataclasses by jsonargparse.

    lit-safety collect --out data/highway-demo
    lit-safety embed --data data/highway-demo --backbone '[ae-conv, random-vit]'
    lit-safety train --config member.yaml --seed 3 --lr 0.003
    lit-safety sweep run sweeps/demo.yaml
    lit-safety train --print_config            # the resolved config, as YAML

Each command's flags are its dataclass's fields, with their defaults and types: a ``--config``
YAML file and flags compose (later wins). Flags may be spelt with dashes or underscores; a list
is written ``'[a, b]'`` (or one item at a time with ``--ood_towns+ a``).
"""

from __future__ import annotations

import os
import sys
import types
import typing
import warnings
from dataclasses import fields

from jsonargparse import ArgumentParser

from lit_safety.backbones.base import MissingWeights
from lit_safety.commands import COMMANDS, TRAIN_ONLY, SweepRunConfig, run_sweep
from lit_safety.config import ConfigError, read_mapping
from lit_safety.data.collect_config import CollectConfig
from lit_safety.data.labels import DataError
from lit_safety.members import RegistryUnavailable
from lit_safety.train import TrainConfig, hyperparameter_types

os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def command_parser(name: str, cls, runner) -> ArgumentParser:
    """One command's parser: its dataclass's fields (or its function's parameters) as flags."""
    p = ArgumentParser(prog=f"lit-safety {name}", description=COMMANDS[name][0])
    if cls is not None:
        p.add_argument("--config", action="config", help="a YAML file of these flags")
        p.add_class_arguments(cls, skip=TRAIN_ONLY if cls is TrainConfig else None)
    elif callable(runner):
        p.add_function_arguments(runner)
    if cls is TrainConfig:  # the methods' hyper-parameters, each the method's default when unset
        group = p.add_argument_group("method hyper-parameters (default: the method's own)")
        for key, kind in sorted(hyperparameter_types().items()):
            group.add_argument(f"--{key}", type=kind | None, default=None)
    if cls is CollectConfig:
        p.add_argument("--progress", type=bool, default=True)
    return p


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(prog="lit-safety", description=__doc__)
    sub = parser.add_subcommands(dest="command")
    for name, (text, cls, runner) in COMMANDS.items():
        if not isinstance(runner, dict):
            sub.add_subcommand(name, command_parser(name, cls, runner), help=text)
            continue
        p = ArgumentParser(prog=f"lit-safety {name}", description=text)  # subcommands of its own
        sub.add_subcommand(name, p, help=text)
        inner = p.add_subcommands(dest="action")
        for action, fn in runner.items():
            q = ArgumentParser(prog=f"lit-safety {name} {action}")
            if fn is run_sweep:
                q.add_class_arguments(SweepRunConfig, as_positional=True)
            else:
                q.add_function_arguments(fn, as_positional=True)
            inner.add_subcommand(action, q, help=(fn.__doc__ or "").split("\n")[0] or None)
    return parser


def instantiate(name: str, ns) -> tuple:
    """The runner and its argument (a config dataclass, or keyword arguments) from a namespace."""
    text, cls, runner = COMMANDS[name]
    if isinstance(runner, dict):
        action = ns.action
        args = ns[action].as_dict()
        if runner[action] is run_sweep:
            return run_sweep, (SweepRunConfig(**args),)
        return runner[action], tuple(args.values())
    args = {k: v for k, v in ns.as_dict().items() if k != "config"}
    if cls is None:
        return runner, tuple(args.values())
    own = {f.name for f in fields(cls)}
    cfg = cls(**{k: v for k, v in args.items() if k in own})
    if cls is TrainConfig:
        cfg.hparams = {k: v for k, v in args.items() if k not in own and v is not None}
        cfg.check(str(ns.config[-1]) if ns.get("config") else "command line")
    if cls is CollectConfig:  # progress is not a setting of the data
        return runner, (cfg, args.get("progress", True))
    return runner, (cfg,)


def config_keys(cls) -> set[str]:
    keys = {f.name for f in fields(cls)} - (TRAIN_ONLY if cls is TrainConfig else set())
    if cls is TrainConfig:
        keys |= set(hyperparameter_types())
    return keys | ({"progress"} if cls is CollectConfig else set())


def check_config_files(argv: list[str]) -> None:
    """Each ``--config`` file is one mapping of the command's own keys, else the file is named."""
    cls = command_class(argv)
    for i, a in enumerate(argv[:-1]):
        if cls is not None and a == "--config":
            read_mapping(argv[i + 1], config_keys(cls), ConfigError)


def typed_flags(cls) -> tuple[set[str], set[str]]:
    """The command's flags that take a list, and those that are true or false."""
    hints = typing.get_type_hints(cls) if cls is not None else {}
    if cls is TrainConfig:
        hints.update(hyperparameter_types())
    lists, bools = set(), set()
    for key, kind in hints.items():
        union = typing.get_origin(kind) in (typing.Union, types.UnionType)
        kinds = typing.get_args(kind) if union else (kind,)
        if any(typing.get_origin(k) is list for k in kinds):
            lists.add(key)
        if bool in kinds:
            bools.add(key)
    return lists, bools | ({"progress"} if cls is CollectConfig else set())


def command_class(argv: list[str]):
    if argv[:2] == ["sweep", "run"]:
        return SweepRunConfig
    return COMMANDS.get(argv[0], (None, None))[1] if argv else None


def normalise_argv(argv: list[str]) -> list[str]:
    """Flags as they were before jsonargparse: ``--max-epochs 3`` is ``--max_epochs 3``; a list
    flag takes its items as separate words (``--backbone a b``) as well as ``'[a, b]'``; and a
    true-or-false flag alone is true (``--dry-run``), or false with ``no-`` (``--no-register``;
    ``--quiet`` is ``--no-progress``).
    """
    lists, bools = typed_flags(command_class(argv))
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        i += 1
        if not (a.startswith("--") and len(a) > 2):
            out.append(a)
            continue
        flag, eq, value = a[2:].partition("=")
        flag = flag.replace("-", "_")
        if flag == "quiet" and "progress" in bools:
            flag = "no_progress"
        if not eq and flag.startswith("no_") and flag[3:] in bools:
            out += [f"--{flag[3:]}", "false"]
            continue
        out.append("--" + flag + eq + value)
        follows = i < len(argv) and not argv[i].startswith("--")
        if flag in bools and not eq and not follows:
            out.append("true")
        elif flag in lists and not eq:
            items = []
            while i < len(argv) and not argv[i].startswith("--"):
                items.append(argv[i])
                i += 1
            single = len(items) == 1 and items[0].lstrip().startswith("[")
            out.append(items[0] if single else "[" + ", ".join(items) + "]")
    return out


def main(argv: list[str] | None = None) -> None:
    from lit_safety.ensembles.spec import SpecError
    from lit_safety.sweep import SweepError

    warnings.filterwarnings("ignore", message=".*treespec.*")  # Lightning's own deprecation notice
    warnings.filterwarnings("ignore", message=".*heartbeat_interval.*")  # Optuna: experimental flag
    argv = normalise_argv(sys.argv[1:] if argv is None else list(argv))
    command = argv[0] if argv else "lit-safety"
    try:
        check_config_files(argv)
        ns = build_parser().parse_args(argv)
        runner, args = instantiate(command, ns[command])
        runner(*args)
    except (DataError, MissingWeights, KeyError, RegistryUnavailable, SweepError, SpecError,
            ConfigError) as e:  # fmt: skip
        if os.environ.get("LIT_SAFETY_DEBUG"):  # the traceback, for a bug report
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"lit-safety {command}: error: {msg}", file=sys.stderr)
        print("  (LIT_SAFETY_DEBUG=1 shows the traceback)", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()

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

import argparse
import functools
import importlib
import os
import sys
import types
import typing
import warnings
from dataclasses import fields

from jsonargparse import ArgumentParser, DefaultHelpFormatter

from lit_safety.commands import (
    COLLECT,
    COMMANDS,
    TRAIN,
    TRAIN_ONLY,
    SweepRunConfig,
    run_sweep,
)
from lit_safety.config import ConfigError, read_mapping
from lit_safety.errors import UserError
from lit_safety.help_text import EXAMPLES, field_help, parameter_help
from lit_safety.method_flags import method_flag_groups

os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
TOP_EPILOG = (
    "examples:\n"
    + "\n".join(f"  {line}" for lines in EXAMPLES.values() for line in lines[:1])
    + "\n\n`lit-safety COMMAND --help` lists a command's flags. Flags may be spelt with dashes or "
    "underscores;\na list is written '[a, b]' or as separate words; a --config YAML file and "
    "flags compose (later wins)."
)


class RawDescriptionHelpFormatter(DefaultHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """jsonargparse's help, with the examples below the flags kept one per line."""


def config_class(spec):
    """A command's config dataclass; a ``"module:Class"`` entry is imported now, for its command."""
    if not isinstance(spec, str):
        return spec
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


@functools.cache
def extra_flags(spec) -> dict[str, tuple[object, object]]:
    """Flags beside the config's fields, as (type, default): train's method hyper-parameters
    (unset: the method's own default) and collect's ``progress`` (not a setting of the data).
    """
    if spec == TRAIN:  # read without Lightning where the cache is current (method_flags.py)
        groups = method_flag_groups()
        return {k: (kind | None, None) for _, params in groups for k, (kind, _) in params.items()}
    return {"progress": (bool, True)} if spec == COLLECT else {}


def add_method_flags(p: ArgumentParser) -> None:
    """Train's method hyper-parameters, one group per class that defines them: the ones every
    member shares, then each method's own (unset: the method's default).
    """
    for title, params in method_flag_groups():
        group = p.add_argument_group(title)
        for name, (kind, text) in params.items():
            group.add_argument(f"--{name}", type=kind | None, default=None, help=text)


def fill_help(p: ArgumentParser, helps: dict[str, str]) -> None:
    """Each flag without a help of its own takes its field's comment (``help_text``)."""
    for action in p._actions:
        key = action.dest.split(".")[-1]
        if key in helps and helps[key] and (not action.help or action.help.startswith("(")):
            action.help = helps[key]


def command_parser(name: str, spec, runner) -> ArgumentParser:
    """One command's parser: its dataclass's fields (or its function's parameters) as flags,
    each with its help, and the command's examples below.
    """
    p = ArgumentParser(
        prog=f"lit-safety {name}",
        description=COMMANDS[name][0],
        epilog=examples_epilog(name),
        formatter_class=RawDescriptionHelpFormatter,
    )
    if spec is not None:
        p.add_argument("--config", action="config", help="a YAML file of these flags")
        cls = config_class(spec)
        p.add_class_arguments(cls, skip=TRAIN_ONLY if spec == TRAIN else None, fail_untyped=False)
        fill_help(p, field_help(cls))
    elif callable(runner):
        p.add_function_arguments(runner)
        fill_help(p, parameter_help(runner))
    if spec == TRAIN:
        add_method_flags(p)
    elif spec == COLLECT:
        p.add_argument("--progress", type=bool, default=True, help="a progress bar per episode")
    return p


def examples_epilog(name: str) -> str | None:
    lines = EXAMPLES.get(name)
    return "examples:\n" + "\n".join(f"  {line}" for line in lines) if lines else None


def build_parser(command: str | None = None) -> ArgumentParser:
    """The parser of ``command`` with all its flags; the others are listed by name and help only,
    so that no command pays for another's imports.
    """
    parser = ArgumentParser(
        prog="lit-safety",
        description=__doc__.split("\n\n")[0],
        epilog=TOP_EPILOG,
        formatter_class=RawDescriptionHelpFormatter,
    )
    sub = parser.add_subcommands(dest="command")
    for name, (text, spec, runner) in COMMANDS.items():
        if name != command:
            sub.add_subcommand(name, ArgumentParser(prog=f"lit-safety {name}"), help=text)
        elif not isinstance(runner, dict):
            sub.add_subcommand(name, command_parser(name, spec, runner), help=text)
        else:
            add_actions(sub, name, text, runner)
    return parser


def add_actions(sub, name: str, text: str, runner: dict) -> None:
    p = ArgumentParser(prog=f"lit-safety {name}", description=text)  # subcommands of its own
    sub.add_subcommand(name, p, help=text)
    inner = p.add_subcommands(dest="action")
    for action, fn in runner.items():
        q = ArgumentParser(
            prog=f"lit-safety {name} {action}",
            epilog=examples_epilog(f"{name} {action}"),
            formatter_class=RawDescriptionHelpFormatter,
        )
        if fn is run_sweep:
            q.add_class_arguments(SweepRunConfig, as_positional=True)
            fill_help(q, field_help(SweepRunConfig))
        else:
            q.add_function_arguments(fn, as_positional=True)
            fill_help(q, parameter_help(fn))
        inner.add_subcommand(action, q, help=(fn.__doc__ or "").split("\n")[0] or None)


def instantiate(name: str, ns) -> tuple:
    """The runner and its argument (a config dataclass, or keyword arguments) from a namespace."""
    text, spec, runner = COMMANDS[name]
    if isinstance(runner, dict):
        action = ns.action
        args = ns[action].as_dict()
        if runner[action] is run_sweep:
            return run_sweep, (SweepRunConfig(**args),)
        return runner[action], tuple(args.values())
    args = {k: v for k, v in ns.as_dict().items() if k != "config"}
    if spec is None:
        return runner, tuple(args.values())
    cls = config_class(spec)
    own = {f.name for f in fields(cls)}
    cfg = cls(**{k: v for k, v in args.items() if k in own})
    if spec == TRAIN:
        cfg.hparams = {k: v for k, v in args.items() if k not in own and v is not None}
        cfg.check(str(ns.config[-1]) if ns.get("config") else "command line")
    if spec == COLLECT:  # progress is not a setting of the data
        return runner, (cfg, args.get("progress", True))
    return runner, (cfg,)


def command_spec(argv: list[str]):
    """The config (class or ``"module:Class"``) of the command that ``argv`` names, if any."""
    if argv[:2] == ["sweep", "run"]:
        return SweepRunConfig
    return COMMANDS.get(argv[0], (None, None))[1] if argv else None


def config_keys(spec) -> set[str]:
    keys = {f.name for f in fields(config_class(spec))} - (TRAIN_ONLY if spec == TRAIN else set())
    return keys | set(extra_flags(spec))


def check_config_files(argv: list[str]) -> None:
    """Each ``--config`` file is one mapping of the command's own keys, else the file is named."""
    spec = command_spec(argv)
    for i, a in enumerate(argv[:-1]):
        if spec is not None and a == "--config":
            read_mapping(argv[i + 1], config_keys(spec), ConfigError)


def typed_flags(spec) -> tuple[set[str], set[str]]:
    """The command's flags that take a list, and those that are true or false."""
    hints = typing.get_type_hints(config_class(spec)) if spec is not None else {}
    hints.update({k: kind for k, (kind, _) in extra_flags(spec).items()})
    lists, bools = set(), set()
    for key, kind in hints.items():
        union = typing.get_origin(kind) in (typing.Union, types.UnionType)
        kinds = typing.get_args(kind) if union else (kind,)
        if any(typing.get_origin(k) is list for k in kinds):
            lists.add(key)
        if bool in kinds:
            bools.add(key)
    return lists, bools


def normalise_argv(argv: list[str]) -> list[str]:
    """Flags as they were before jsonargparse: ``--max-epochs 3`` is ``--max_epochs 3``; a list
    flag takes its items as separate words (``--backbone a b``) as well as ``'[a, b]'``; and a
    true-or-false flag alone is true (``--dry-run``), or false with ``no-`` (``--no-register``;
    ``--quiet`` is ``--no-progress``).
    """
    lists, bools = typed_flags(command_spec(argv))
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        i += 1
        if not (a.startswith("--") and len(a) > 2):
            out.append(a)
            continue
        flag, eq, value = a[2:].partition("=")
        flag = flag.replace("-", "_")
        if flag == "filter" and argv[:1] == ["closed-loop"]:
            flag = "spec"  # closed-loop's flag before it was named for what it takes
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


def user_errors() -> tuple[type[Exception], ...]:
    """The mistakes a user can fix, printed in one line with exit status 2 (``errors``)."""
    return (UserError,)


def main(argv: list[str] | None = None) -> None:
    warnings.filterwarnings("ignore", message=".*heartbeat_interval.*")  # Optuna: experimental flag
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv[0] if argv else "lit-safety"
    try:
        argv = normalise_argv(argv)
        check_config_files(argv)
        ns = build_parser(command).parse_args(argv)
        runner, args = instantiate(command, ns[command])
        runner(*args)
    except Exception as e:
        if not isinstance(e, user_errors()) or os.environ.get("LIT_SAFETY_DEBUG"):
            raise  # a bug, or the traceback asked for, for a bug report
        print(f"lit-safety {command}: error: {e}", file=sys.stderr)
        print("  (LIT_SAFETY_DEBUG=1 shows the traceback)", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()

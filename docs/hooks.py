"""MkDocs hooks: the reference pages generated from the code, so that they cannot drift.

- ``reference/cli.md``: every command's ``--help``, as the CLI prints it;
- ``reference/specs.md``: every key of each spec and config file, with its type, default and
  help, read from the config dataclasses (the help is the comment on the field's line);
- ``evidence/experiments.md``, ``evidence/member-recipe.md`` and ``evidence/data-limit.md``: the
  research index, the members' recipe and what limits the members, from ``experiments/``,
  where they live beside their specs.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
from dataclasses import MISSING, fields, is_dataclass
from pathlib import Path

from mkdocs.structure.files import File

REPO = Path(__file__).resolve().parents[1]


def command_help(argv: list[str]) -> str:
    from lit_safety.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        main([*argv, "--help"])
    return out.getvalue()


def cli_page() -> str:
    from lit_safety.commands import COMMANDS

    os.environ.setdefault("COLUMNS", "100")
    parts = [
        "# Command line",
        "",
        "Every command and flag, as `lit-safety COMMAND --help` prints it (generated when the "
        "docs are built). Bad input exits 2 with one line naming the field.",
        "",
        "```text",
        command_help([]).rstrip(),
        "```",
    ]
    for name, (_, _, runner) in COMMANDS.items():
        commands = [[name, a] for a in runner] if isinstance(runner, dict) else [[name]]
        for argv in commands:
            parts += ["", f"## `lit-safety {' '.join(argv)}`", "", "```text"]
            parts += [command_help(argv).rstrip(), "```"]
    return "\n".join(parts) + "\n"


def default_of(f) -> str:
    if f.default is not MISSING:
        return f"`{f.default!r}`"
    if f.default_factory is not MISSING:
        return f"`{f.default_factory()!r}`"
    return "required"


def spec_table(cls) -> list[str]:
    import typing

    from lit_safety.config import describe
    from lit_safety.help_text import field_help

    helps, hints = field_help(cls), typing.get_type_hints(cls)
    rows = ["| key | type | default | what it sets |", "| --- | --- | --- | --- |"]
    for f in fields(cls):
        if f.name == "source":
            continue
        text = re.sub(r"\s+", " ", helps.get(f.name, "")).replace("|", "\\|")
        kind = describe(hints.get(f.name, f.type)).replace("|", "\\|")
        default = default_of(f).replace("|", "\\|")
        rows.append(f"| `{f.name}` | {kind} | {default} | {text} |")
    return rows


def specs_page() -> str:
    import importlib

    parts = [
        "# Spec and config files",
        "",
        "Every key of each file, read from its config dataclass when the docs are built. A file "
        "holds a YAML mapping of these keys; an unknown key, or a value of another type, is "
        "refused naming the file and the key.",
    ]
    from lit_safety.help_text import SPEC_FILES

    for title, where in SPEC_FILES.items():
        module, _, name = where.partition(":")
        cls = getattr(importlib.import_module(module), name)
        assert is_dataclass(cls), name
        doc = (cls.__doc__ or "").strip().split("\n\n")[0]
        parts += ["", f"## {title}", "", re.sub(r"\s+", " ", doc), "", *spec_table(cls)]
    return "\n".join(parts) + "\n"


# links of the experiments' pages to what the site holds; any other file is named, not linked
SITE_PAGES = {
    "member_recipe.md": "member-recipe.md",
    "data_limit.md": "data-limit.md",
    "../docs/pages/guide/closed-loop.md": "../guide/closed-loop.md",
}


def from_experiments(name: str) -> str:
    """A page of ``experiments/``, its links to files of the repository given as their paths."""
    text = (REPO / "experiments" / name).read_text()

    def link(m: re.Match) -> str:
        label, target = m[1], m[2]
        if target.startswith(("http:", "https:", "#")):
            return m[0]
        if target in SITE_PAGES:
            return f"[{label}]({SITE_PAGES[target]})"
        return label if label.startswith("`") else f"`{label}`"

    return re.sub(r"\[([^\]]+)\]\(([^)]+)\)", link, text)


def on_files(files, config):
    pages = {
        "reference/cli.md": cli_page(),
        "reference/specs.md": specs_page(),
        "evidence/experiments.md": from_experiments("README.md"),
        "evidence/member-recipe.md": from_experiments("member_recipe.md"),
        "evidence/data-limit.md": from_experiments("data_limit.md"),
    }
    for path, content in pages.items():
        files.append(File.generated(config, path, content=content))
    return files

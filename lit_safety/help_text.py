"""Every flag's help, read from the comment that documents its field in the source.

The config dataclasses and the methods' ``__init__`` document each setting with a comment on
its line (or a comment block just above it): that comment is the one source of the help text,
so ``--help`` cannot drift from the code. A trailing comment continued on the comment lines
right below it is read whole. Beside it, the text that is not in a field: each command's
examples (``EXAMPLES``) and the spec files the docs' reference lists (``SPEC_FILES``).
"""

from __future__ import annotations

import ast
import functools
import inspect
import io
import textwrap
import tokenize

# every file a user writes, by the class that reads it: the docs' spec reference lists each key
# with its help (docs/hooks.py), and a test holds every key to having one
SPEC_FILES = {
    "Sweep spec (`lit-safety sweep run FILE`)": "lit_safety.sweep.spec:SweepSpec",
    "Ensembles spec (`lit-safety ensembles --spec FILE`)": "lit_safety.ensembles.spec:EnsembleSpec",
    "Closed-loop spec (`lit-safety closed-loop --spec FILE`)": (
        "lit_safety.filter.closed_loop_spec:ClosedLoopSpec"
    ),
    "A closed-loop filter (each entry of `filters:`)": "lit_safety.filter.filter_spec:FilterSpec",
    "A member (`lit-safety train --config FILE`)": "lit_safety.train_config:TrainConfig",
    "A collection (`lit-safety collect --config FILE`)": (
        "lit_safety.data.collect_config:CollectConfig"
    ),
    "The demo (`lit-safety demo --config FILE`)": "lit_safety.demo_config:DemoConfig",
}


# each command's examples, printed below its flags (the first of each in ``lit-safety --help``)
EXAMPLES = {
    "collect": ["lit-safety collect --out data/highway-demo --episodes-per-type 20"],
    "pretrain-backbone": ["lit-safety pretrain-backbone --data data/highway-demo"],
    "embed": [
        "lit-safety embed --data data/highway-demo --backbone ae-conv random-vit",
        "lit-safety embed --data /data/DeepAccident --backbone clip --weights "
        "~/weights/clip-vit-b32",
    ],
    "data": [
        "lit-safety data --data data/highway-demo --backbones ae-conv",
        "lit-safety data --data data/highway-demo --verify true    # every image's bytes",
    ],
    "train": [
        "lit-safety train --method idbf --backbone ae-conv --seed 42 --data data/highway-demo",
        "lit-safety train --config member.yaml --seed 3 --lr 0.003",
        "lit-safety train --print_config    # the resolved config, as YAML",
    ],
    "members list": ["lit-safety members list", "lit-safety members list --ensembles true"],
    "members relocate": ["lit-safety members relocate    # after moving or copying the checkout"],
    "sweep run": [
        "lit-safety sweep run sweeps/demo.yaml",
        "lit-safety sweep run sweeps/demo.yaml --seed 1    # a replicate, pool demo-s1",
    ],
    "sweep status": ["lit-safety sweep status sweeps/demo.yaml"],
    "ensembles": [
        "lit-safety ensembles --spec sweeps/ensembles-demo.yaml",
        "lit-safety ensembles --spec sweeps/ensembles-demo.yaml --eval-data data/other-set",
    ],
    "closed-loop": ["lit-safety closed-loop --spec sweeps/closed-loop-demo.yaml"],
    "demo": ["lit-safety demo"],
    "backbones": ["lit-safety backbones"],
}


def _comments(source: str) -> dict[int, tuple[str, bool]]:
    """{line: (comment text, whether the line holds code too)} of a source text."""
    out, code_lines = {}, set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            text = tok.string.lstrip("#").strip()
            if text.startswith("noqa"):  # a linter's note is not the help
                text = text.partition(" ")[2].strip() if " " in text else ""
            out[tok.start[0]] = text
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
            code_lines.update(range(tok.start[0], tok.end[0] + 1))
    return {line: (text, line in code_lines) for line, text in out.items()}


def _block_above(comments: dict[int, tuple[str, bool]], line: int) -> list[str]:
    """The comment-only lines right above ``line``."""
    out, prev = [], line - 1
    while prev in comments and not comments[prev][1]:
        out.insert(0, comments[prev][0])
        prev -= 1
    return out


def _helps(comments: dict[int, tuple[str, bool]], names_and_lines) -> dict[str, str]:
    """Each name's help: its line's trailing comment, else the comment block above it. A block
    above a name that has a trailing comment of its own continues the previous name's.
    """
    out: dict[str, list[str]] = {}
    previous = None
    for name, line in names_and_lines:
        above = _block_above(comments, line)
        if line in comments and comments[line][1]:
            if previous is not None and out.get(previous):
                out[previous] += above
            out[name] = [comments[line][0]]
            previous = name
        else:
            out[name] = above
            previous = None
    return {k: " ".join(v) for k, v in out.items() if v}


def _parsed(obj) -> tuple[str, ast.AST] | None:
    """The dedented source of a class or function and its first statement's node."""
    try:
        source = textwrap.dedent(inspect.getsource(obj))
    except (OSError, TypeError):
        return None
    return source, ast.parse(source).body[0]


@functools.cache
def _class_fields(cls) -> dict[str, str]:
    if (parsed := _parsed(cls)) is None:
        return {}
    source, node = parsed
    fields = [
        (stmt.target.id, stmt.lineno)
        for stmt in node.body
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
    ]
    return _helps(_comments(source), fields)


def field_help(cls) -> dict[str, str]:
    """{field: help} of a dataclass and its bases (a subclass's comment wins)."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        out.update({k: v for k, v in _class_fields(klass).items() if v})
    return out


@functools.cache
def parameter_help(fn) -> dict[str, str]:
    """{parameter: help} of a function whose signature has one parameter a line."""
    if (parsed := _parsed(fn)) is None:
        return {}
    source, node = parsed
    params = [(arg.arg, arg.lineno) for arg in [*node.args.args, *node.args.kwonlyargs]]
    return _helps(_comments(source), params)

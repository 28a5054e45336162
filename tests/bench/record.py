"""The figures ``make bench`` prints, kept as data: a row each in ``experiments/results/bench.csv``
with the machine that measured it, so that figures of several machine kinds sit side by side and
the README needs no prose copy of them.

A figure is a value with its unit; where it has an anchor (a baseline run in the same process,
or a target), the anchor's name and value and the ratio value / anchor go beside it.
"""

from __future__ import annotations

import csv
import datetime
import functools
import io
import os
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[2] / "experiments" / "results" / "bench.csv"
FIELDS = (
    "date",
    "git_commit",
    "cpu_model",
    "cpu_family",
    "cpu_model_number",
    "cpu_capability",
    "cores",
    "torch",
    "suite",
    "figure",
    "value",
    "unit",
    "anchor",
    "anchor_value",
    "ratio",
    "settings",
)

_rows: list[dict] = []
_suite = [""]


@functools.cache
def machine() -> dict[str, str]:
    """The machine kind: the members' own provenance (commit, torch, its CPU kernels, the model
    name), and /proc/cpuinfo's family and model, which tell Zen 1 from Zen 3 where the name says
    only "AMD EPYC"."""
    import subprocess

    from lit_safety.members import cpu_info, provenance

    dirty = subprocess.run(
        ["git", "diff", "--quiet", "HEAD", "--", "lit_safety", "tests"], capture_output=True
    ).returncode
    known = provenance()
    return {
        "git_commit": known["git_commit"] + ("+changes" if dirty else ""),
        "cpu_model": known["cpu_model"],
        "cpu_family": cpu_info().get("cpu family", ""),
        "cpu_model_number": cpu_info().get("model", ""),
        "cpu_capability": known["cpu_capability"],
        "cores": str(os.cpu_count() or ""),
        "torch": known["torch_version"],
    }


def begin(suite: str) -> None:
    """A suite starts: the machine and the tree are read now (``machine`` is cached), as the code
    the figures come from is the code imported when the run began, whatever is edited after.
    """
    _suite[0] = suite
    machine()


def record(
    figure: str,
    value: float,
    unit: str,
    anchor: str = "",
    anchor_value: float | None = None,
    settings: str = "",
) -> None:
    """One figure of the running suite; ``anchor``: what it is measured against."""
    ratio = "" if not anchor_value else f"{value / anchor_value:.4g}"
    _rows.append(
        {
            "suite": _suite[0],
            "figure": figure,
            "value": f"{value:.6g}",
            "unit": unit,
            "anchor": anchor,
            "anchor_value": "" if anchor_value is None else f"{anchor_value:.6g}",
            "ratio": ratio,
            "settings": settings,
        }
    )


def save(path: Path = RESULTS) -> Path | None:
    """Append this run's rows to ``path``, under a lock and by an atomic replace."""
    if not _rows:
        return None
    from lit_safety.locks import file_lock

    stamp = {"date": datetime.date.today().isoformat(), **machine()}
    path.parent.mkdir(parents=True, exist_ok=True)
    with file_lock(path.with_name(f".{path.name}.lock"), what=str(path)):
        old = path.read_text() if path.exists() else ""
        out = io.StringIO()
        writer = csv.DictWriter(out, FIELDS, lineterminator="\n")
        if not old:
            writer.writeheader()
        writer.writerows({**stamp, **row} for row in _rows)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(old + out.getvalue())
        os.replace(tmp, path)
    count = len(_rows)
    _rows.clear()
    print(f"{count} figures appended to {path}")
    return path

"""The demo's report: one Markdown page with the data, the paper's tables, plots, closed-loop
results, the paper's claims checked on this data, and what vision adds over the control alone.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def _section(folder: Path, name: str) -> str:
    path = folder / name
    return path.read_text() if path.exists() else "_not produced_\n"


def _balanced(m: dict, split: str, kind: str) -> float | None:
    v = m.get(f"{split}/{kind}_bal_acc")
    return None if v is None else 100 * v


def write_demo_report(cfg, seconds: dict, out: Path) -> Path:
    from lit_safety.data.datamodule import SafetyDataModule

    folder = out.parent
    dm = SafetyDataModule(cfg.data, cfg.backbones[:1], ood_towns=cfg.ood_towns)
    dm.setup()
    s = dm.scenarios
    accidents = s.accident_scenarios
    lines = [
        "# lit_safety demo: ensembles of vision-based safety filters on highway-env",
        "",
        f"Data: `{cfg.data}`, {s.frames.scenario.nunique()} scenarios ({accidents} with a collision), "
        f"{len(s.frames)} frames, {len(s.cameras)} cameras, backbones {', '.join(cfg.backbones)}; "
        f"OOD towns {', '.join(cfg.ood_towns)}.",
        "",
        "## Data: segments per label, town and split",
        "",
        dm.summary().reset_index().to_markdown(index=False),
        "",
        "## Table 1: ensembles, members and large models (test split, %; 95 % bootstrap intervals)",
        "",
        _section(folder, "table1.md"),
        "![ensembles against members](ensemble_vs_members.png)",
        "",
        "![EIR](eir.png)",
        "",
        "## Table 2: EIR on IND and OOD test data (%)",
        "",
        _section(folder, "table2.md"),
        "## Consensus (all M1 x M2 combinations)",
        "",
        _section(folder, "consensus.md"),
        "## The paper's claims on this data",
        "",
        _section(folder, "claims.md"),
        "## What vision adds",
        "",
    ]
    ref_path = folder / "reference.json"
    results_path = folder / "results.json"
    if ref_path.exists() and results_path.exists():
        ref = json.loads(ref_path.read_text())
        members = [r for r in json.loads(results_path.read_text())["table1"] if r["aggregation"] == "member"
                   and r["group"] == "Member models"]  # fmt: skip
        lines += [
            "| model | test state bal. acc. | test action bal. acc. | OOD action bal. acc. |",
            "| --- | --- | --- | --- |",
        ]
        for name, m in ref.items():
            cells = [
                _balanced(m, "test", "state"),
                _balanced(m, "test", "action"),
                _balanced(m, "ood_test", "action"),
            ]
            lines.append(
                f"| {name} | " + " | ".join("-" if c is None else f"{c:.1f}" for c in cells) + " |"
            )
        for r in members:
            state = (
                None if r.get("state_safe") is None else 50 * (r["state_safe"] + r["state_unsafe"])
            )
            action = 50 * (r["action_safe"] + r["action_unsafe"])
            lines.append(
                f"| {r['methods']} {r['backbones']} members (mean) | {'-' if state is None else f'{state:.1f}'} | {action:.1f} | - |"
            )
        lines += ["", "The control-only rows are the same methods trained on the same labels with every embedding "
                  "set to zero: the gap to the member rows is what the cameras add. The ground-truth rows read the "
                  "label files' object lines (positions and velocities of the nearest vehicles) instead of images: "
                  "what a perfect perception of the scene would allow.", ""]  # fmt: skip
    lines += ["## Closed loop: the reference driver with and without the filter", "",
              _section(folder, "closed_loop.md"), "![collision rate](closed_loop.png)", "",
              "## Stage times (seconds, when each stage last ran)", "",
              "| stage | seconds |", "| --- | --- |", *[f"| {k} | {v:.0f} |" for k, v in seconds.items()], "",
              "Open the MLflow UI with `make ui` (http://127.0.0.1:5000) to compare the runs."]  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out)
    return out

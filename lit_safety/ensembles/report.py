"""Tables in the paper's layout (CSV, Markdown, LaTeX), plots, and the build's MLflow run."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pandas as pd


def pct(v) -> str:
    return "-" if v is None or v != v else f"{100 * v:.2f}"


def cell(row: dict, key: str) -> str:
    if row.get(key) is None:
        return "-"
    if f"{key}_std" in row:
        return f"{pct(row[key])} ± {pct(row[f'{key}_std'])}"
    ci = row.get(f"{key.split('_')[0]}_ci")
    if ci:
        lo, hi = ci[0] if key.endswith("_safe") else ci[1]
        return f"{pct(row[key])} [{pct(lo)}, {pct(hi)}]"
    return pct(row[key])


def table1_frame(rows: list[dict]) -> pd.DataFrame:
    return pd.DataFrame([{
        "Aggr. method": r["group"], "Training method": r["methods"], "Backbone": r["backbones"], "N": r["members"],
        "Safe states": cell(r, "state_safe"), "Unsafe states": cell(r, "state_unsafe"),
        "EIR states": pct(r.get("state_eir")), "Safe actions": cell(r, "action_safe"),
        "Unsafe actions": cell(r, "action_unsafe"), "EIR actions": pct(r.get("action_eir")),
    } for r in rows])  # fmt: skip


def table2_frame(rows: list[dict]) -> pd.DataFrame:
    return pd.DataFrame([{
        "Training method": r["method"], "Test set": r["test_set"],
        "Majority EIR states": pct(r["majority_state_eir"]), "Majority EIR actions": pct(r["majority_action_eir"]),
        "Averaging EIR states": pct(r["uniform_state_eir"]), "Averaging EIR actions": pct(r["uniform_action_eir"]),
    } for r in rows])  # fmt: skip


def consensus_frame(rows: list[dict]) -> pd.DataFrame:
    return pd.DataFrame([{
        "Setting": r["setting"].replace("_", "-"), "M1 x M2": r["combinations"], "Safe actions": cell(r, "action_safe"),
        "Unsafe actions": cell(r, "action_unsafe"), "Calls to M3 (%)": cell(r, "m3_calls"),
    } for r in rows])  # fmt: skip


def write_table(df: pd.DataFrame, folder: Path, stem: str) -> None:
    for ext, text in (("csv", df.to_csv(index=False)), ("md", df.to_markdown(index=False)),
                      ("tex", df.to_latex(index=False, escape=True))):  # fmt: skip
        tmp = folder / f"{stem}.{ext}.tmp"
        tmp.write_text(text)
        os.replace(tmp, folder / f"{stem}.{ext}")


AGGREGATION_COLOURS = {"majority": "C0", "uniform": "C1", "weighted": "C2"}


def _bars(
    ens: list[dict], values: list[float], ylabel: str, title: str, path: Path, overlay=None
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(14, 6))
    ax.bar(
        range(len(ens)),
        values,
        color=[AGGREGATION_COLOURS.get(r["aggregation"], "C3") for r in ens],
    )
    ax.axhline(0, color="k", lw=0.8)
    if overlay:
        overlay(ax)
    ax.set_xticks(
        range(len(ens)), [f"{r['methods']} {r['backbones']}" for r in ens], fontsize=7, rotation=90
    )
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plots(t1: list[dict], folder: Path) -> list[Path]:
    ens = [r for r in t1 if r["aggregation"] != "member"]
    members = {(r["methods"], r["backbones"]): r for r in t1 if r["aggregation"] == "member"}

    def member_lines(ax) -> None:
        for i, r in enumerate(ens):
            m = members.get((r["methods"], r["backbones"]))
            if m:
                ax.plot(
                    [i - 0.4, i + 0.4],
                    [50 * (m["action_safe"] + m["action_unsafe"])] * 2,
                    "k-",
                    lw=2,
                )

    balanced = [50 * (r["action_safe"] + r["action_unsafe"]) for r in ens]
    eir = [100 * (r.get("action_eir") or 0) for r in ens]
    return [
        _bars(ens, balanced, "balanced action accuracy (%)",
              "Ensembles (bars) against their mean member (black lines); blue majority, orange uniform, green weighted",
              folder / "ensemble_vs_members.png", member_lines),
        _bars(ens, eir, "action EIR (%)",
              "Action EIR per ensemble; blue majority (0-1 loss), orange uniform and green weighted (ReLU loss)",
              folder / "eir.png"),
    ]  # fmt: skip


def write_report(folder: Path, t1, t2, cons, claims, members: dict) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    write_table(table1_frame(t1), folder, "table1")
    if t2:
        write_table(table2_frame(t2), folder, "table2")
    if cons:
        write_table(consensus_frame(cons), folder, "consensus")
    (folder / "claims.json").write_text(json.dumps(claims, indent=2))
    (folder / "results.json").write_text(json.dumps({"table1": t1, "table2": t2, "consensus": cons,
                                                     "members": members}, indent=2, default=str))  # fmt: skip
    lines = ["| claim | holds | evidence |", "| --- | --- | --- |"]
    lines += [
        f"| {c['claim']} | {'yes' if c['holds'] else 'no'} | {c['evidence']} |" for c in claims
    ]
    (folder / "claims.md").write_text("\n".join(lines) + "\n")
    plots(t1, folder)
    return sorted(folder.iterdir())

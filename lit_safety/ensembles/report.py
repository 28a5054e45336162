"""Tables in the paper's layout (CSV, Markdown, LaTeX), plots, and the build's MLflow run."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd


def pct(v) -> str:
    return "-" if v is None or v != v else f"{100 * v:.2f}"


def cell(row: dict, key: str) -> str:
    if row.get(key) is None:
        return "-"
    if f"{key}_std" in row:
        return f"{pct(row[key])} ± {pct(row[f'{key}_std'])}"
    ci = row.get(f"{key.split('_')[0]}_ci") if key.endswith(("_safe", "_unsafe")) else None
    if ci:
        lo, hi = ci[0] if key.endswith("_safe") else ci[1]
        return f"{pct(row[key])} [{pct(lo)}, {pct(hi)}]"
    return pct(row[key])


def delta(c: dict | None) -> str:
    """A paired difference in points with its clustered interval, starred where it excludes 0."""
    if not c:
        return "-"
    lo, hi = c["ci"]
    star = "" if c["verdict"] == "not significant" else "*"
    return f"{100 * c['delta']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]{star}"


def table1_frame(rows: list[dict]) -> pd.DataFrame:
    return pd.DataFrame(
        [
            {
                "Aggr. method": r["group"],
                "Training method": r["methods"],
                "Backbone": r["backbones"],
                "N": r["members"],
                "Safe states": cell(r, "state_safe"),
                "Unsafe states": cell(r, "state_unsafe"),
                "EIR states": pct(r.get("state_eir")),
                "Safe actions": cell(r, "action_safe"),
                "Unsafe actions": cell(r, "action_unsafe"),
                "EIR actions": pct(r.get("action_eir")),
                "Infeasible (safe states)": cell(r, "infeasible"),
                "AUC states": cell(r, "state_auc"),
                "AUC actions": cell(r, "action_auc"),
                "Δ vs mean member": delta(r.get("action_vs_mean")),
                "Δ vs best member (val)": delta(r.get("action_vs_best")),
                "One-class members": one_class_cell(r),
            }
            for r in rows
        ]
    )


def one_class_cell(row: dict) -> str:
    """The members that collapsed, and on what: "2 of 5 (actions 2, states 1)"."""
    if "one_class" not in row:
        return "-"
    text = f"{row['one_class']} of {row['members']}"
    if "state_one_class" in row:
        text += f" (actions {row['action_one_class']}, states {row['state_one_class']})"
    return text


def claims_frame(claims: list[dict]) -> pd.DataFrame:
    return pd.DataFrame(
        [
            {
                "claim": c["claim"],
                "verdict": c["verdict"],
                "Δ (points)": "-" if c.get("delta") is None else f"{100 * c['delta']:+.2f}",
                "95 % CI": "-"
                if not c.get("ci")
                else f"[{100 * c['ci'][0]:+.2f}, {100 * c['ci'][1]:+.2f}]",
                "segments / scenarios": "-"
                if not c.get("n_segments")
                else f"{c['n_segments']} / {c['n_scenarios']}",
                "note": c.get("evidence") or c.get("kind", ""),
            }
            for c in claims
        ]
    )


def claims_summary(claims: list[dict]) -> list[str]:
    """One line per family: how many of its comparisons hold, fail or are not significant."""
    lines = []
    for family in dict.fromkeys(c["family"] for c in claims):
        part = [c for c in claims if c["family"] == family]
        counts = {
            v: sum(c["verdict"] == v for c in part) for v in ("holds", "fails", "not significant")
        }
        lines.append(
            f"- **{family}**: {counts['holds']} hold, {counts['fails']} fail, "
            f"{counts['not significant']} not significant, of {len(part)}"
        )
    return lines


def mdd_line(t1: list[dict], sizes: dict) -> str:
    """The minimum detectable differences that the test split allows, from the paired Δs' spread."""
    parts = []
    for key, what in (
        ("action_vs_mean", "the mean member"),
        ("action_vs_best", "the best member (val)"),
    ):
        mdds = [r[key]["mdd"] for r in t1 if r.get(key)]
        if mdds:
            parts.append(
                f"against {what}: median {100 * float(np.median(mdds)):.2f}, largest "
                f"{100 * max(mdds):.2f} points"
            )
    if not parts:
        return ""
    s = sizes.get("test", {})
    return (
        "Minimum detectable difference (paired, α = 0.05, power 0.8) of ensemble − member "
        "balanced action "
        f"accuracy on the IND test split ({s.get('scenarios')} scenarios, {s.get('segments')} "
        "segments), " + "; ".join(parts) + "."
    )


def table2_frame(rows: list[dict]) -> pd.DataFrame:
    return pd.DataFrame(
        [
            {
                "Training method": r["method"],
                "Test set": r["test_set"],
                "Majority EIR states": pct(r["majority_state_eir"]),
                "Majority EIR actions": pct(r["majority_action_eir"]),
                "Averaging EIR states": pct(r["uniform_state_eir"]),
                "Averaging EIR actions": pct(r["uniform_action_eir"]),
            }
            for r in rows
        ]
    )


def consensus_frame(rows: list[dict]) -> pd.DataFrame:
    return pd.DataFrame(
        [
            {
                "Setting": r["setting"].replace("_", "-"),
                "M1 x M2": r["combinations"],
                "Safe actions": cell(r, "action_safe"),
                "Unsafe actions": cell(r, "action_unsafe"),
                "Calls to M3 (%)": cell(r, "m3_calls"),
            }
            for r in rows
        ]
    )


def write_table(df: pd.DataFrame, folder: Path, stem: str) -> None:
    for ext, text in (
        ("csv", df.to_csv(index=False)),
        ("md", df.to_markdown(index=False)),
        ("tex", df.to_latex(index=False, escape=True)),
    ):
        tmp = folder / f"{stem}.{ext}.tmp"
        tmp.write_text(text)
        os.replace(tmp, folder / f"{stem}.{ext}")


COLOUR_NAMES = ("blue", "orange", "green", "red", "purple", "brown", "pink", "grey")


def colours(rows: list[dict]) -> dict[str, str]:
    """Each aggregation's colour, in the order the rows give them (the spec's ``aggregations``)."""
    order = list(dict.fromkeys(r["aggregation"] for r in rows))
    return {name: f"C{i % len(COLOUR_NAMES)}" for i, name in enumerate(order)}


def colour_legend(rows: list[dict]) -> str:
    """The plots' colours in words: "blue majority, orange uniform, ..."."""
    return ", ".join(f"{COLOUR_NAMES[int(c[1:])]} {name}" for name, c in colours(rows).items())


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
        color=[colours(ens)[r["aggregation"]] for r in ens],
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


def forest(ens: list[dict], path: Path) -> Path:
    """Per ensemble row, the paired Δ (points) against its mean member and its val-best member."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 0.28 * len(ens) + 1.5))
    y = np.arange(len(ens))[::-1]
    for offset, key, marker in ((0.15, "action_vs_mean", "o"), (-0.15, "action_vs_best", "s")):
        for yi, r in zip(y, ens, strict=True):
            c = r.get(key)
            if not c:
                continue
            colour = colours(ens)[r["aggregation"]]
            significant = c["ci"][0] > 0 or c["ci"][1] < 0
            ax.errorbar(
                100 * c["delta"],
                yi + offset,
                xerr=[[100 * (c["delta"] - c["ci"][0])], [100 * (c["ci"][1] - c["delta"])]],
                fmt=marker,
                color=colour,
                markerfacecolor=colour if significant else "white",
                ms=4.5 if significant else 4,
                capsize=2,
            )
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(
        y, [f"{r['aggregation']} {r['methods']} {r['backbones']}" for r in ens], fontsize=7
    )
    ax.set_xlabel(
        "Δ balanced action accuracy (points), 95 % CI by scenario:\n○ vs mean member, □ vs best "
        "member (chosen on val)\nfilled: the interval excludes 0; hollow: not significant"
    )
    ax.set_title(colour_legend(ens), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plots(t1: list[dict], folder: Path) -> list[Path]:
    ens = [r for r in t1 if r["aggregation"] != "member"]
    eir = [100 * (r.get("action_eir") or 0) for r in ens]
    return [
        forest(ens, folder / "ensemble_vs_members.png"),
        _bars(
            ens,
            eir,
            "action EIR (%)",
            f"Action EIR per ensemble ({colour_legend(ens)}); votes by the 0-1 loss (empirical), "
            "averages by the ReLU loss (>= 0 by convexity)",
            folder / "eir.png",
        ),
    ]


def vision_frame(rows: list[dict]) -> pd.DataFrame:
    return pd.DataFrame(
        [
            {
                "model": r["model"],
                "member": r["member"],
                "test action bal. acc.": pct(r["action_bal"]),
                "test state bal. acc.": pct(r.get("state_bal")),
                "inputs": r.get("inputs", ""),
            }
            for r in rows
        ]
    )


def write_report(
    folder: Path, t1, t2, cons, claims, members: dict, vision=(), sizes=None
) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    sizes = sizes or {}
    write_table(table1_frame(t1), folder, "table1")
    if t2:
        write_table(table2_frame(t2), folder, "table2")
    if cons:
        write_table(consensus_frame(cons), folder, "consensus")
    if vision:
        write_table(vision_frame(list(vision)), folder, "vision")
    (folder / "claims.json").write_text(json.dumps(claims, indent=2, default=float))
    (folder / "results.json").write_text(
        json.dumps(
            {
                "table1": t1,
                "table2": t2,
                "consensus": cons,
                "vision": list(vision),
                "sizes": sizes,
                "members": members,
            },
            indent=2,
            default=str,
        )
    )
    text = [
        mdd_line(t1, sizes),
        "",
        *claims_summary(claims),
        "",
        claims_frame(claims).to_markdown(index=False),
    ]
    (folder / "claims.md").write_text("\n".join(text) + "\n")
    plots(t1, folder)
    return sorted(folder.iterdir())

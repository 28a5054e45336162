"""The demo's report: one Markdown page with the data, the paper's tables, plots, closed-loop
results, the paper's claims checked on this data, and what vision adds over what a car knows
without cameras.
"""

from __future__ import annotations

import os
from pathlib import Path

from lit_safety.ensembles.scoring import ONE_CLASS_SHARE


def _section(folder: Path, name: str) -> str:
    path = folder / name
    return path.read_text() if path.exists() else "_not produced_\n"


def _balanced(m: dict, split: str, kind: str) -> float | None:
    v = m.get(f"{split}/{kind}_bal_acc")
    return None if v is None else 100 * v


def write_demo_report(cfg, seconds: dict, out: Path) -> Path:
    """The demo's report; one function (70 lines) as it writes the document top to bottom."""
    folder = out.parent
    dm = cfg.datamodule(cfg.backbones[:1])
    dm.setup()
    s = dm.scenarios
    accidents = int(
        s.frames.drop_duplicates("scenario").scenario_type.str.endswith("_accident").sum()
    )
    rates = ""
    if s.frame_labels is not None:
        state_safe, action_safe = s.frame_labels
        rates = (
            f" Unsafe frames: {1 - action_safe.mean():.1%} of actions, "
            f"{1 - state_safe.mean():.1%} of states."
        )
    lines = [
        "# lit_safety demo: ensembles of vision-based safety filters on highway-env",
        "",
        f"Data: `{cfg.data}`, {s.frames.scenario.nunique()} scenarios ({accidents} with a "
        "collision), "
        f"{len(s.frames)} frames, {len(s.cameras)} cameras, backbones {', '.join(cfg.backbones)}; "
        f"OOD towns {', '.join(cfg.ood_towns)}.{rates}",
        "",
        "## Data: segments per label, town and split",
        "",
        dm.summary().reset_index().to_markdown(index=False),
        "",
        f"Labels: {s.info.get('labels', 'rule')}"
        + (
            " (the simulator's counterfactual check of each frame's control and state; see "
            "dataset.json)"
            if s.info.get("labels") == "counterfactual"
            else ""
        )
        + ".",
        "",
        "## Table 1: ensembles, members and large models (IND test split, %; 95 % intervals "
        "resampled by scenario; Δ in points, paired, * where the interval excludes 0)",
        "",
        _section(folder, "table1.md"),
        f"One-class members: a pool's members that give one answer (safe, or unsafe) to at least "
        f"{100 * ONE_CLASS_SHARE:.0f} % of the scored test frames, for actions or (CBF members) "
        "for states. They have collapsed and tell nothing apart, though their balanced accuracy "
        "reads 50 %.",
        "",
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
    lines += [
        _section(folder, "vision.md"),
        "",
        "Each row's `inputs` says what it reads; every learner is fitted on the same train split "
        "and scored on the same control-matched frames. Three yardsticks bound a vision member: "
        "what a car knows without cameras (its controls and its own speed: *proprioception*; the "
        "row that also gets the scenario type and the time is a benchmark artefact, as no car "
        "knows its scenario type, and a good member must beat it too), what the frozen embeddings "
        "hold (the *probes*: a member below the linear probe has lost in training what its inputs "
        "carry), and perfect perception (the label files' object lines, given to gradient "
        "boosting and to the members' own methods). The paired differences, with 95 % intervals "
        "resampled by scenario, are the `vision` claims above.",
        "",
    ]
    lines += [
        "## Closed loop: the reference driver behind each filter",
        "",
        "An episode fails by a collision, by leaving the road, or by a stall (less than half the "
        "unfiltered car's distance on the same seed). Failure intervals are Wilson's; the paired "
        "tests resample episodes and give McNemar's exact p; `progress_diff_m` is the paired "
        "difference in distance travelled.",
        "",
        "These episodes are few: they show the filters working, not which is better. What decides "
        "a filter against random interventions at its own rate is a pre-registered run on fresh "
        "seeds, 200 to 1,600 IND episodes each: `lit-safety closed-loop --spec "
        "experiments/specs/closed-loop-confirm.yaml` (the QP's correction), "
        "`experiments/specs/closed-loop-confirm-recovery.yaml` (the labels' recovery policy as "
        "the correction), and `experiments/specs/closed-loop-confirm-low-rate.yaml` with its "
        "replication on 1,200 episodes, `experiments/specs/closed-loop-replicate-low-rate.yaml` "
        "(braking only where the members are confident), and over four trainings of that recipe, "
        "each at the margin that flags 0.10 of its training frames, "
        '`experiments/specs/closed-loop-confirm-rate-pools.yaml` (docs: "Where the evidence '
        'stands").',
        "",
        _section(folder, "closed_loop.md"),
        "![failures](closed_loop.png)",
        "",
        "## Stage times (seconds, when each stage last ran)",
        "",
        "| stage | seconds |",
        "| --- | --- |",
        *[f"| {k} | {v:.0f} |" for k, v in seconds.items()],
        "",
        "Open the MLflow UI with `make ui` (http://127.0.0.1:5000) to compare the runs.",
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out)
    return out

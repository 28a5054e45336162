"""The closed loop's tables: every failure counted, Wilson intervals, and paired tests.

A stall is decided here, against the unfiltered car on the same seed. The paired tests compare
each learned filter with no filter and with the no-perception baselines on the same episodes:
the failure-rate difference with a 95 % interval resampled by episode, the exact McNemar p-value,
and a verdict (the filter fails less: ``holds``; more: ``fails``; else ``not significant``). A
verdict needs both the interval to exclude 0 and McNemar's p < 0.05: on a handful of episodes
the bootstrap interval collapses (two episodes give [-1, -1]) while the exact test does not.
Each pair also carries the difference in distance travelled, on the same resamples, and its
interval's verdict (``more_progress``): two filters that fail equally often are told apart by
what they cost the driver.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from lit_safety.members import experiment_id, provenance
from lit_safety.stats import Resamples, mcnemar_p, paired_mean, sign_flip_p, wilson
from lit_safety.stats import verdict as interval_verdict


def mark_failures(df: pd.DataFrame, stall_fraction: float) -> pd.DataFrame:
    """Add ``stalled`` (progress < stall_fraction x the unfiltered car's) and ``failure``."""
    ref = df[df["filter"] == "none"].set_index("seed").progress
    df = df.copy()
    df["stalled"] = ~df.collided & ~df.off_road & (df.progress < stall_fraction * df.seed.map(ref))
    df["failure"] = np.select(
        [df.collided, df.off_road, df.stalled], ["collision", "off_road", "stall"], "none"
    )
    df["failed"] = df.failure != "none"
    return df


def summary(df: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for (split, name), g in df.groupby(["split", "filter"], sort=False):
        n, k = len(g), int(g.failed.sum())
        lo, hi = wilson(k, n)
        steps, normal = g.steps.sum(), g[g.normal_driver]
        rows.append(
            {
                "split": split,
                "filter": name,
                "episodes": n,
                "failure_rate": k / n,
                "failure_ci": f"[{lo:.2f}, {hi:.2f}]",
                "collision": g.collided.mean(),
                "off_road": (g.failure == "off_road").mean(),
                "stall": (g.failure == "stall").mean(),
                "progress_m": g.progress.mean(),
                "interventions_per_step": g.interventions.sum() / steps,
                "false_intervention_rate": g.false_interventions.sum()
                / max(1, g.ref_safe_steps.sum()),
                "true_intervention_rate": (g.interventions - g.false_interventions).sum()
                / max(1, (g.steps - g.ref_safe_steps).sum()),
                "normal_driver_interventions_per_step": normal.interventions.sum()
                / max(1, normal.steps.sum()),
                "mean_correction": g.correction.mean(),
                "corner_steps": g.corner_steps.sum() / steps,
                "off_road_steps": g.off_road_steps.sum() / steps,
                "fallback_steps": g.fallback_steps.sum() / steps,
                "return": g.reward.mean(),
                "backbone_ms": g.backbone_ms.mean(),
                "heads_ms": g.heads_ms.mean(),
                "qp_ms": g.qp_ms.mean(),
            }
        )
    return pd.DataFrame(rows)


def baseline_names(spec) -> set[str]:
    return {f.name for f in spec.filters if f.is_baseline}


def matched_targets(spec) -> dict[str, str]:
    """Each baseline matched to a filter's rate (``rate: match:F``), by name: its target F."""
    return {f.name: f.match_target for f in spec.filters if f.match_target}


def paired_tests(df: pd.DataFrame, spec, n_boot: int = 2000) -> pd.DataFrame:
    """Each learned filter against each baseline, on all episodes (IND and OOD together); an
    oracle (or a learned baseline) that a baseline is matched to (``rate: match:oracle``) is
    tested like a learned filter: does its aim beat the same interventions at random?
    """
    base = baseline_names(spec)
    # a random-braking baseline matched to filter F is compared with F only
    matched = matched_targets(spec)
    targets = set(matched.values())
    learned = [f.name for f in spec.filters if f.name not in base or f.name in targets]
    against = [f.name for f in spec.filters if f.is_baseline and not f.is_oracle]
    wide = df.pivot_table(index="seed", columns="filter", values="failed", aggfunc="first").astype(
        bool
    )
    progress = df.pivot_table(index="seed", columns="filter", values="progress", aggfunc="first")
    r = Resamples.draw(wide.index.to_numpy(), n_boot, seed=0)
    rows = []
    for a in learned:
        for b in against:
            if matched.get(b, a) != a or (a in base and b in targets):
                continue  # a baseline that is a target (as an oracle) meets no other such one
            c = paired_mean(r, wide[a].to_numpy(), wide[b].to_numpy())
            worse, better = int((wide[a] & ~wide[b]).sum()), int((~wide[a] & wide[b]).sum())
            # fewer failures is better, so the claim "a beats b" holds when a - b is below 0
            p = mcnemar_p(worse, better)
            # what the filter costs or saves in distance, on the same resamples: at an equal
            # failure rate, the filter that keeps the car moving is the better one
            m = paired_mean(r, progress[a].to_numpy(), progress[b].to_numpy())
            rows.append(
                {
                    "filter": a,
                    "against": b,
                    "episodes": c.n_samples,
                    "failure_diff": c.delta,
                    "ci": f"[{c.ci[0]:+.3f}, {c.ci[1]:+.3f}]",
                    "mdd": c.mdd,
                    "filter_only_fails": worse,
                    "baseline_only_fails": better,
                    "mcnemar_p": p,
                    "fewer_failures": failure_verdict(c.ci, p),
                    "progress_diff_m": m.delta,
                    "progress_ci": f"[{m.ci[0]:+.1f}, {m.ci[1]:+.1f}]",
                    "more_progress": interval_verdict(m.ci),
                }
            )
    return pd.DataFrame(rows + pooled_tests(spec, wide, progress, r, against, matched))


def multiplicity_note(tests: pd.DataFrame) -> str:
    """How many verdicts the table prints, and what that means for one of them."""
    n = len(tests)
    if n < 2:
        return ""
    return (
        f"The table prints {n} tests, each at α = 0.05 and none corrected for the others: "
        f"about {0.05 * n:.1f} would hold by chance if no filter differed from its baseline, "
        "so a claim is decided by a pre-registered test, not by a row here."
    )


def failure_verdict(ci: tuple[float, float], p: float) -> str:
    """Fewer failures "holds" when the interval lies below 0 and p < 0.05; more "fails"."""
    return (
        "not significant"
        if p >= 0.05
        else "holds"
        if ci[1] < 0
        else "fails"
        if ci[0] > 0
        else "not significant"
    )


def pooled_tests(
    spec, wide, progress, r: Resamples, against: list[str], matched: dict
) -> list[dict]:
    """A filter replicated over pools (``pools:``) against each baseline, pooled: per episode the
    difference averaged over the pools (a matched baseline: each pool's own), resampled by
    episode, with a sign-flip p in place of McNemar's, which takes one pair of filters.
    ``matched``: each matched baseline's target filter.
    """
    families: dict[str, list[str]] = {}
    for f in spec.filters:
        if f.replica_of is not None:
            families.setdefault(f.replica_of, []).append(f.name)
    of = {n: fam for fam, names in families.items() for n in names}  # replica -> its family
    unmatched = [b for b in against if b not in matched]  # a matched one meets its own target only
    rows = []
    for name, reps in families.items():
        if reps[0] in matched:  # a matched baseline's replicas, not a filter's
            continue
        mine = sorted({of[b] for b, target in matched.items() if of.get(target) == name})
        for b in [*unmatched, *mine]:
            others = [f"{b}@{a[len(name) + 1 :]}" if b in mine else b for a in reps]
            pairs = list(zip(reps, others, strict=True))
            d, dp = (
                np.mean([t[a].to_numpy(float) - t[o].to_numpy(float) for a, o in pairs], 0)
                for t in (wide, progress)
            )
            c, m = (paired_mean(r, x, np.zeros_like(x)) for x in (d, dp))
            p = sign_flip_p(d)
            rows.append(
                {
                    "filter": f"{name} ({len(reps)} pools)",
                    "against": b,
                    "episodes": c.n_samples,
                    "failure_diff": c.delta,
                    "ci": f"[{c.ci[0]:+.3f}, {c.ci[1]:+.3f}]",
                    "mdd": c.mdd,
                    "sign_flip_p": p,
                    "fewer_failures": failure_verdict(c.ci, p),
                    "progress_diff_m": m.delta,
                    "progress_ci": f"[{m.ci[0]:+.1f}, {m.ci[1]:+.1f}]",
                    "more_progress": interval_verdict(m.ci),
                }
            )
    return rows


def plot_order(spec) -> list[str]:
    """The filters in the spec's order, each matched baseline right after the filter it is
    matched to, so that every comparison the tests make stands side by side.
    """
    names = [f.name for f in spec.filters]
    matched = matched_targets(spec)
    order = []
    for name in names:
        if name in matched and matched[name] in names:
            continue
        order.append(name)
        order += [m for m, target in matched.items() if target == name]
    return order


def plot(table: pd.DataFrame, path: Path, order: list[str] | None = None) -> None:
    """One panel per split: each filter's failures by kind, stacked, with the Wilson interval of
    the failure rate; a matched baseline sits just below its filter, on a paler bar.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgba

    splits = list(dict.fromkeys(table.split))
    order = order or list(dict.fromkeys(table["filter"]))
    fig, axes = plt.subplots(
        1,
        len(splits),
        figsize=(5.5 * len(splits), 0.38 * len(order) + 1.6),
        sharey=True,
        squeeze=False,
    )
    kinds = (("collision", "C3"), ("off_road", "C1"), ("stall", "C7"))
    for ax, split in zip(axes[0], splits, strict=True):
        part = table[table.split == split].set_index("filter").reindex(order)
        y = np.arange(len(order))[::-1]
        left = np.zeros(len(order))
        baseline = np.array([":" in name for name in order])
        for kind, colour in kinds:
            values = 100 * part[kind].fillna(0).to_numpy()
            shades = [to_rgba(colour, 0.45 if b else 0.9) for b in baseline]
            ax.barh(y, values, 0.7, left=left, color=shades, label=kind.replace("_", " "))
            left += values
        n = part["episodes"].fillna(0).to_numpy().astype(int)
        k = np.round(part["failure_rate"].fillna(0).to_numpy() * n).astype(int)
        bounds = np.array(
            [wilson(int(ki), int(ni)) if ni else (0.0, 0.0) for ki, ni in zip(k, n, strict=True)]
        )
        rate = 100 * k / np.maximum(n, 1)
        ax.errorbar(
            rate,
            y,
            xerr=[rate - 100 * bounds[:, 0], 100 * bounds[:, 1] - rate],
            fmt="none",
            ecolor="k",
            capsize=3,
            lw=1,
        )
        ax.set_xlim(0, 100)
        ax.set_title(
            f"{split.upper()}: episodes failed (%), {int(n.max()) if len(n) else 0} a filter"
        )
        ax.set_yticks(y, order, fontsize=8)
        ax.grid(axis="x", alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="lower center",
        ncol=3,
        fontsize=8,
        title="failures by kind; whiskers: 95 % Wilson interval; paler: a matched baseline",
    )
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def operating_points(spec) -> str:
    """The margins that ``margin: rate:q`` set, and the share of training frames each flags."""
    rows = [
        f"- {f.name}: margin {c.margin:+.4f}, intervening on {c.share:.3f} of "
        f"{c.frames} training frames (rate:{c.rate})"
        for f in spec.filters
        if (c := f.calibration)
    ]
    return "\n\nOperating points set by rate:\n\n" + "\n".join(rows) if rows else ""


def write_results(spec, rows: list[dict], log) -> Path:
    import mlflow

    folder = Path(spec.reports) / spec.name
    folder.mkdir(parents=True, exist_ok=True)
    df = mark_failures(pd.DataFrame(rows), spec.stall_fraction)
    df.to_csv(folder / "closed_loop_episodes.csv", index=False)
    table = summary(df)
    tests = paired_tests(df, spec)
    table.to_csv(folder / "closed_loop.csv", index=False)
    tests.to_csv(folder / "closed_loop_tests.csv", index=False)
    md = (
        table.to_markdown(index=False, floatfmt=".3f")
        + operating_points(spec)
        + "\n\nPaired tests (all episodes; failure = collision, off-road or stall). `mdd`: the "
        "minimum detectable difference in failure rate (α = 0.05 two-sided, power 0.8) at the "
        "variance these episodes show. A random-braking baseline matched to a filter brakes at "
        "exactly that filter's rate on each split, on a stream of its own. "
        + multiplicity_note(tests)
        + "\n\n"
        + (tests.to_markdown(index=False, floatfmt=".3f") if len(tests) else "_no learned filter_")
        + "\n"
    )
    (folder / "closed_loop.md").write_text(md)
    plot(table, folder / "closed_loop.png", plot_order(spec))
    with mlflow.start_run(experiment_id=experiment_id("closed-loop"), run_name=spec.name):
        mlflow.log_params(
            {"spec": spec.source, "episodes": spec.episodes, "seed": spec.seed, **provenance()}
        )
        for _, r in table.iterrows():
            p = re.sub(
                r"[^\w\-. :/]", "_", f"{r['split']}.{r['filter']}"
            )  # MLflow's allowed characters
            mlflow.log_metrics(
                {
                    f"{p}.failure_rate": r.failure_rate,
                    f"{p}.collision_rate": r.collision,
                    f"{p}.off_road_rate": r.off_road,
                    f"{p}.interventions_per_step": r.interventions_per_step,
                }
            )
        for f in (
            "closed_loop.csv",
            "closed_loop.md",
            "closed_loop.png",
            "closed_loop_episodes.csv",
            "closed_loop_tests.csv",
        ):
            mlflow.log_artifact(str(folder / f))
    log(
        table[
            [
                "split",
                "filter",
                "episodes",
                "failure_rate",
                "failure_ci",
                "collision",
                "off_road",
                "stall",
                "interventions_per_step",
                "corner_steps",
            ]
        ].to_string(index=False)
    )
    if len(tests):
        log(tests.to_string(index=False))
    log(f"[closed-loop] table in {folder}/closed_loop.md")
    return folder

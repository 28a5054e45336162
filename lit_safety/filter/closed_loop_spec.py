"""A closed-loop spec: the episodes every filter drives, and the filters.

Checked when it is read, before any episode runs; ``pools:`` replicates a filter over pools.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lit_safety.config import is_number, load_config, require, require_name, require_positive
from lit_safety.data.simulator import IND_TYPES, OOD_TYPES
from lit_safety.filter.operating_point import check_margin, margin_rate
from lit_safety.filter.policies import ensemble_selector, filter_kinds
from lit_safety.filter.policy import ENSEMBLE, ORACLES, SpecError, corrections_of, match_target

# a filter's keys; ``replica_of`` is set by ``pools:`` (replicate_pools), not by hand
FILTER_KEYS = {
    "name",
    "aggregation",
    "members",
    "solver",
    "rate",
    "fallback",
    "metric",
    "weights",
    "consensus",
    "ensemble",
    "margin",
    "pools",
    "replica_of",
    "correction",
    "horizon_s",
}


@dataclass
class ClosedLoopSpec:
    """The episodes every filter drives and the filters; a filter's own keys are ``FILTER_KEYS``."""

    name: str = "closed-loop"
    data: str = "data/highway-demo"  # the collected dataset: its settings replay its scenarios
    reports: str = "reports"
    episodes: int = 5  # per scenario type
    seconds: float | None = None  # per episode (default: the dataset's own)
    seed: int = 10_000
    scenario_types: dict = field(default_factory=dict)  # {ind: [...], ood: [...]}
    filters: list[dict] = field(default_factory=list)
    window: int = 5  # frames the members see
    workers: int = 2
    stall_fraction: float = 0.5  # stalled: less than this fraction of the unfiltered distance
    fallback: str = "brake"  # an infeasible QP's control (qp.FALLBACKS); a filter may override
    metric: str = "box"  # the QP's distance (README: measured); a filter may override
    source: str = "spec"

    def check(self, path: str) -> None:
        require_name(path, "name", self.name)  # it names reports/<name>/
        require_positive(
            path, {"episodes": self.episodes, "workers": self.workers, "window": self.window}
        )
        if self.seconds is not None:
            require_positive(path, {"seconds": self.seconds}, 0.2)
        v = self.stall_fraction
        require(
            isinstance(v, int | float) and 0 <= v <= 1,
            path,
            "stall_fraction",
            "a fraction in [0, 1]",
            v,
        )
        for split, types in self.scenario_types.items():
            bad = [t for t in types if t not in (*IND_TYPES, *OOD_TYPES)]
            if bad:
                raise SpecError(
                    f"{path}: scenario_types.{split}: unknown {bad}; known: {IND_TYPES + OOD_TYPES}"
                )
        names = [f.get("name") for f in self.filters]
        for f in self.filters:
            if "ensemble" in f:  # a registered ensemble brings its own aggregation
                f.setdefault("aggregation", ENSEMBLE)
                ensemble_selector(f)
                if f["aggregation"] != ENSEMBLE or "members" in f:
                    raise SpecError(
                        f"{path}: filter {f.get('name')}: an ensemble filter takes its "
                        "members and aggregation from the registered ensemble"
                    )
            margin = f.get("margin", 0.0)
            require(
                check_margin(margin),
                path,
                f"filter {f.get('name')}: margin",
                "a number (rows ask a·u + b >= margin), or rate:q with 0 < q < 1 (the margin "
                "that intervenes on a share q of the training frames)",
                margin,
            )
            if margin_rate(margin) is not None and "members" not in f:
                raise SpecError(
                    f"{path}: filter {f.get('name')}: margin {margin} is read from the "
                    "members' training frames; it needs members (an ensemble filter "
                    "takes a number)"
                )
            if "correction" in f:  # what an intervention sends
                allowed = corrections_of(f.get("aggregation", "none"))
                require(
                    f["correction"] in allowed,
                    path,
                    f"filter {f.get('name')}: correction",
                    f"one of {list(allowed)}"
                    if allowed
                    else f"no correction on {f.get('aggregation', 'none')} (it never intervenes "
                    "or picks its own control)",
                    f["correction"],
                )
            if "horizon_s" in f:  # an oracle's own check of u_ref, held this long
                h = f["horizon_s"]
                require(
                    f.get("aggregation") in ORACLES and is_number(h) and h > 0,
                    path,
                    f"filter {f.get('name')}: horizon_s",
                    f"a positive number of seconds, on an oracle ({', '.join(ORACLES)})",
                    h,
                )
            bad = set(f) - FILTER_KEYS
            if bad:
                raise SpecError(f"{path}: filter {f.get('name')}: unknown key(s) {sorted(bad)}")
            if f.get("aggregation", "none") not in filter_kinds():
                raise SpecError(
                    f"{path}: filter {f.get('name')}: aggregation {f.get('aggregation')!r} "
                    f"is not one of {filter_kinds()}"
                )
            if "pools" in f:
                pools = f["pools"]
                require(
                    isinstance(pools, list)
                    and len(pools) >= 2
                    and all(isinstance(x, str) for x in pools)
                    and len(set(pools)) == len(pools),
                    path,
                    f"filter {f.get('name')}: pools",
                    "a list of two or more distinct pool names",
                    pools,
                )
                if "members" not in f or "ensemble" in f:
                    raise SpecError(
                        f"{path}: filter {f.get('name')}: pools needs members "
                        "(each member selector is re-pointed at each pool)"
                    )
                chosen = [m for m in f["members"] if not isinstance(m, dict) or set(m) != {"model"}]
                if chosen:
                    raise SpecError(
                        f"{path}: filter {f.get('name')}: with pools, members name a model "
                        f"only (the pool picks the versions), got {chosen}"
                    )
            if match_target(f) and match_target(f) not in names:
                raise SpecError(
                    f"{path}: filter {f['name']}: rate {f['rate']} names no filter of the spec"
                )
            if match_target(f) and match_target(self.filters[names.index(match_target(f))]):
                raise SpecError(
                    f"{path}: filter {f['name']}: rate {f['rate']} names a filter whose "
                    "own rate is matched; match a filter that sets its own rate"
                )


def load_spec(path: str) -> ClosedLoopSpec:
    """Read and check a closed-loop spec; the unfiltered baseline ``none`` is always driven."""
    spec = load_config(path, ClosedLoopSpec, SpecError)
    if "none" not in [f.get("aggregation") for f in spec.filters]:
        spec.filters.insert(0, {"name": "none", "aggregation": "none"})
    spec.filters = replicate_pools(spec.filters)
    return spec


def replicate_pools(filters: list[dict]) -> list[dict]:
    """A filter with ``pools: [p1, p2, ...]`` becomes one filter per pool, ``name@p``, its members
    drawn from that pool; a baseline matched to it (``rate: match:name``) becomes one per pool,
    matched to that pool's filter. One pool is one training of the recipe; several tell whether
    a result is the recipe's or one training's (the report pools their paired tests).
    """
    replicas = {f["name"]: f["pools"] for f in filters if "pools" in f}
    out = []
    for f in filters:
        target = match_target(f)
        if f["name"] in replicas:
            base = {k: v for k, v in f.items() if k != "pools"}
            out += [
                {
                    **base,
                    "name": f"{f['name']}@{p}",
                    "replica_of": f["name"],
                    "members": [{**m, "pool": p} for m in f["members"]],
                }
                for p in f["pools"]
            ]
        elif target in replicas:
            out += [
                {
                    **f,
                    "name": f"{f['name']}@{p}",
                    "rate": f"match:{target}@{p}",
                    "replica_of": f["name"],
                }
                for p in replicas[target]
            ]
        else:
            out.append(f)
    return out

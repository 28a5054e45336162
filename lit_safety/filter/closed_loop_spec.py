"""A closed-loop spec: the episodes every filter drives, and the filters.

Checked when it is read, before any episode runs; each filter is read into a ``FilterSpec``;
``pools:`` replicates a filter over pools.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from lit_safety.config import load_config, require, require_name, require_positive
from lit_safety.data.simulator import IND_TYPES, OOD_TYPES
from lit_safety.filter.filter_spec import FilterSpec, check_qp_settings
from lit_safety.filter.policy import SpecError


@dataclass
class ClosedLoopSpec:
    """The episodes every filter drives and the filters (``FilterSpec``, one per entry)."""

    name: str = "closed-loop"  # names reports/<name>/
    data: str = "data/highway-demo"  # the collected dataset: its settings replay its scenarios
    reports: str = "reports"  # where reports/<name>/ is written
    episodes: int = 5  # per scenario type
    seconds: float | None = None  # per episode (default: the dataset's own)
    seed: int = 10_000  # every episode's seed derives from it (paired: the same for each filter)
    scenario_types: dict[str, list[str]] = field(default_factory=dict)  # {ind: [..], ood: [..]}
    filters: list[FilterSpec] = field(default_factory=list)  # mappings are read into these
    window: int = 5  # frames the members see
    workers: int = 2  # episode processes
    stall_fraction: float = 0.5  # stalled: less than this fraction of the unfiltered distance
    fallback: str = "brake"  # an infeasible QP's control (qp.FALLBACKS); a filter may override
    metric: str = "box"  # the QP's distance (docs: measured); a filter may override
    source: str = "spec"

    def __post_init__(self) -> None:
        """Each filter read into a ``FilterSpec`` (and checked alone) as the spec is built."""
        filters = self.filters
        require(isinstance(filters, list), self.source, "filters", "a list of filters", filters)
        self.filters = [
            f if isinstance(f, FilterSpec) else FilterSpec.parse(self.source, f) for f in filters
        ]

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
        check_qp_settings(path, "", self.fallback, self.metric)
        for split, types in self.scenario_types.items():
            bad = [t for t in types if t not in (*IND_TYPES, *OOD_TYPES)]
            if bad:
                raise SpecError(
                    f"{path}: scenario_types.{split}: unknown {bad}; known: {IND_TYPES + OOD_TYPES}"
                )
        check_together(path, self.filters)


def check_together(path: str, filters: list[FilterSpec]) -> None:
    """What the filters of one spec must agree on: distinct names, and matched rates that name
    a filter of the spec which sets its own rate.
    """
    names = [f.name for f in filters]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise SpecError(f"{path}: filters: each name once; named twice: {twice}")
    by_name = dict(zip(names, filters, strict=True))
    for f in filters:
        target = f.match_target
        if target and target not in by_name:
            raise SpecError(f"{path}: filter {f.name}: rate {f.rate} names no filter of the spec")
        if target and by_name[target].match_target:
            raise SpecError(
                f"{path}: filter {f.name}: rate {f.rate} names a filter whose "
                "own rate is matched; match a filter that sets its own rate"
            )


def load_spec(path: str) -> ClosedLoopSpec:
    """Read and check a closed-loop spec; the unfiltered baseline ``none`` is always driven."""
    spec = load_config(path, ClosedLoopSpec, SpecError)
    if "none" not in [f.aggregation for f in spec.filters]:
        spec.filters.insert(0, FilterSpec(name="none", aggregation="none"))
    spec.filters = replicate_pools(spec.filters)
    check_together(path, spec.filters)  # a replica's name may meet a filter's own
    return spec


def replicate_pools(filters: list[FilterSpec]) -> list[FilterSpec]:
    """A filter with ``pools: [p1, p2, ...]`` becomes one filter per pool, ``name@p``, its members
    drawn from that pool; a baseline matched to it (``rate: match:name``) becomes one per pool,
    matched to that pool's filter. One pool is one training of the recipe; several tell whether
    a result is the recipe's or one training's (the report pools their paired tests).
    """
    replicas = {f.name: f.pools for f in filters if f.pools is not None}
    out = []
    for f in filters:
        target = f.match_target
        if f.name in replicas:
            out += [
                replace(
                    f,
                    name=f"{f.name}@{p}",
                    replica_of=f.name,
                    members=[{**m, "pool": p} for m in f.members],
                    pools=None,
                )
                for p in f.pools
            ]
        elif target in replicas:
            out += [
                replace(f, name=f"{f.name}@{p}", rate=f"match:{target}@{p}", replica_of=f.name)
                for p in replicas[target]
            ]
        else:
            out.append(f)
    return out

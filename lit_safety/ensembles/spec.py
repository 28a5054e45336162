"""Ensemble specs (YAML) and how they pick members through the MLflow registry.

A selector is ``{model: NAME, pool: P}`` (every version with an alias ``P-k``),
``{model: NAME, version: N}``, ``{model: NAME, alias: A}`` or ``{model: NAME, tag: KEY=VALUE}``.
Pools for the Table 1 grid are ``{method}-{backbone}`` under the spec's ``pool``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lit_safety.aggregators import AGGREGATORS
from lit_safety.config import ConfigError, DataConfig, load_config, require_name
from lit_safety.members import client as registry_client
from lit_safety.members import pool_versions, registered_name

# Table 1's rows: each method alone, all three, and the two CBFs (those the spec's methods allow)
PAPER_AGGREGATIONS = ("majority", "uniform", "weighted")
PAPER_COMBOS = (("idbf",), ("sablas",), ("dh",), ("sablas", "idbf", "dh"), ("sablas", "idbf"))


class SpecError(ConfigError):
    """A spec that cannot be built; raised before any scoring."""


@dataclass(frozen=True)
class MemberRef:
    name: str
    version: str
    method: str
    backbone: str
    head: str
    source: str
    run_id: str
    split_hash: str = ""  # the split it was trained on ("" for members trained before it was kept)

    @property
    def key(self) -> str:
        return f"{self.name}:{self.version}"


@dataclass(kw_only=True)
class EnsembleSpec(DataConfig):
    """Which pools to score, on the split their members were trained on (``DataConfig``)."""

    name: str  # names reports/<name>/ and the registered ensembles, ensemble-<name>
    pool: str  # the sweep's pool each member selector reads (a sweep's name, or <name>-s<K>)
    methods: list[str]  # registered methods whose pools Table 1 combines
    backbones: list[str]  # backbones whose pools Table 1 combines
    large: dict = field(default_factory=dict)  # {methods: [...], backbone: B, heads: [...]}
    # consensus settings: {setting: {m1: selector, m2: selector}}; M3 is the majority of all
    consensus: dict = field(default_factory=dict)
    table2: dict = field(default_factory=dict)  # {backbone: B, methods: [...]}
    bootstrap: int = 2000  # scenario-level resamples for every interval
    weights: dict = field(default_factory=dict)  # the weighted ensembles' fit: {steps, lr}
    # rows beside the members: {label: selector}, e.g. members trained on ground-truth objects
    references: dict = field(default_factory=dict)
    reports: str = "reports"  # where reports/<name>/ is written
    source: str = "spec"
    method_combos: list[list[str]] | None = None  # Table 1's method rows; None: PAPER_COMBOS
    register: bool = True  # each Table 1 ensemble as a version of ensemble-<name> (registered.py)
    # Table 1's aggregations, in its order (the plots' colours follow it): registry names
    aggregations: list[str] = field(default_factory=lambda: list(PAPER_AGGREGATIONS))

    def check(self, source: str) -> None:
        self.check_data(source)
        require_name(source, "name", self.name)  # it names reports/<name>/ and ensemble-<name>

        for name in self.aggregations:
            known = name in AGGREGATORS and AGGREGATORS.get(name).from_pool
            if not known:
                usable = [n for n in AGGREGATORS.names() if AGGREGATORS.get(n).from_pool]
                raise SpecError(
                    f"{source}: aggregations: {name!r} is not an aggregator Table 1 can "
                    f"build from a pool; expected among {usable}"
                )
        if not self.aggregations:
            raise SpecError(f"{source}: aggregations: expected at least one")
        for combo in self.method_combos or []:
            if not isinstance(combo, list) or not combo or set(combo) - set(self.methods):
                raise SpecError(
                    f"{source}: method_combos: {combo!r} must be a non-empty list of "
                    f"the spec's methods {self.methods}"
                )

    def combos(self) -> list[tuple[str, ...]]:
        """The method combinations of Table 1: the spec's own, else the paper's that fit."""
        if self.method_combos is not None:
            return [tuple(c) for c in self.method_combos]
        return [c for c in PAPER_COMBOS if set(c) <= set(self.methods)]

    def pools(self) -> dict[str, dict]:
        """Every pool the spec needs, as selectors, keyed by row label."""
        grid = [(m, b, "member") for m in self.methods for b in self.backbones]
        grid += [
            (m, self.large["backbone"], h)
            for m in self.large.get("methods", [])
            for h in self.large.get("heads", [])
        ]
        return {
            registered_name(*k): {"model": registered_name(*k), "pool": self.pool} for k in grid
        }


def load_spec(path: str | Path) -> EnsembleSpec:
    return load_config(path, EnsembleSpec, SpecError)


def resolve(selector: dict, client) -> list[MemberRef]:
    """Registered versions a selector names (an empty list if it names none)."""
    name = selector.get("model")
    if not name:
        raise SpecError(f"selector {selector} needs 'model'")
    if not client.search_registered_models(f"name = '{name}'", max_results=1):
        return []
    rm = client.get_registered_model(name)
    if "version" in selector:
        versions = [client.get_model_version(name, str(selector["version"]))]
    elif "alias" in selector:
        v = rm.aliases.get(selector["alias"])
        versions = [client.get_model_version(name, v)] if v else []
    elif "pool" in selector:
        ranked = pool_versions(rm.aliases, selector["pool"])
        versions = [client.get_model_version(name, v) for _, v in ranked]
    elif "tag" in selector:
        key, _, value = str(selector["tag"]).partition("=")
        versions = [
            mv
            for mv in client.search_model_versions(f"name = '{name}'")
            if mv.tags.get(key) == value
        ]
    else:
        raise SpecError(f"selector {selector} needs one of version, alias, pool or tag")
    return [
        MemberRef(
            name,
            str(mv.version),
            mv.tags.get("method", ""),
            mv.tags.get("backbone", ""),
            mv.tags.get("head", "member"),
            mv.source,
            mv.run_id,
            mv.tags.get("split_hash", ""),
        )
        for mv in versions
    ]


def resolve_all(spec: EnsembleSpec, client) -> tuple[dict[str, list[MemberRef]], dict[str, dict]]:
    """Pools, consensus picks and references; fails listing everything missing before any scoring.

    References are returned as pools whose label starts with ``reference:``.
    """
    pools = {label: resolve(sel, client) for label, sel in spec.pools().items()}
    for label, sel in spec.references.items():
        pools[f"reference:{label}"] = resolve(sel, client)
    picks: dict[str, dict] = {}
    for setting, sel in spec.consensus.items():
        if setting == "m3":
            continue
        picks[setting] = {role: resolve(sel[role], client) for role in ("m1", "m2")}
    selectors = {**spec.pools(), **{f"reference:{k}": v for k, v in spec.references.items()}}
    missing = [
        f"{label} (selector {selectors[label]})" for label, refs in pools.items() if not refs
    ]
    missing += [
        f"consensus {s}.{r} (selector {spec.consensus[s][r]})"
        for s, roles in picks.items()
        for r, refs in roles.items()
        if not refs
    ]
    if missing:
        raise SpecError(f"{spec.source}: the registry has no members for: " + "; ".join(missing))
    return pools, picks


def listed_members(spec: EnsembleSpec, log=print):
    """``resolve_all``, each pool and consensus pick logged, and the members they hold (each once,
    in order): what a build scores, and all that a dry run needs (no Lightning).
    """
    pools, picks = resolve_all(spec, registry_client())
    every = [*pools.values(), *[refs for roles in picks.values() for refs in roles.values()]]
    members = list(dict.fromkeys(r for refs in every for r in refs))
    for label, refs in pools.items():
        log(f"[ensembles] pool {label}: " + ", ".join(f"v{r.version}" for r in refs))
    for setting, roles in picks.items():
        log(
            f"[ensembles] consensus {setting}: M1 {[r.key for r in roles['m1']]}, M2 "
            f"{[r.key for r in roles['m2']]}"
        )
    return pools, picks, members


def dry_run(path: str | Path, log=print) -> None:
    """``lit-safety ensembles --dry-run``: the members a spec resolves to, with nothing scored."""
    _, _, members = listed_members(load_spec(path), log)
    log(f"[ensembles] {len(members)} members resolve; dry run, nothing scored")

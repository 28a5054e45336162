"""One filter of a closed-loop spec, typed.

A spec's ``filters:`` entries are read into ``FilterSpec`` once, when the spec is loaded, and
checked there; everything downstream (the operating point, the policies, the report) reads
attributes, never keys. The kinds and their corrections live in ``policy``, below this module.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from lit_safety.aggregators import create_aggregator
from lit_safety.config import check_types, is_number, require
from lit_safety.filter.policy import (
    BASELINES,
    ENSEMBLE,
    ORACLES,
    SpecError,
    corrections_of,
    filter_kinds,
)
from lit_safety.filter.qp import FALLBACKS, available_solvers
from lit_safety.filter.safety_filter import ALIASES, METRICS

RATE = "rate:"  # margin: rate:q, the margin that intervenes on a share q of the training frames
MATCH = "match:"  # rate: match:F, filter F's own intervention rate
DEFAULT_BRAKING_RATE = 0.1  # a braking baseline's share of steps where it names no rate


def margin_rate(margin) -> float | None:
    """The share in ``margin: rate:q``, or None for a numeric margin
    (checked by ``check_margin``).
    """
    s = str(margin)
    return float(s.removeprefix(RATE)) if s.startswith(RATE) else None


def check_margin(margin) -> bool:
    """A margin is a number, or ``rate:q`` with 0 < q < 1."""
    if is_number(margin):
        return True
    try:
        q = margin_rate(margin)
    except ValueError:
        return False
    return q is not None and 0 < q < 1


def check_qp_settings(source: str, where: str, fallback, metric) -> None:
    """A QP's fallback and metric, where given, are among the filter's (``qp.FALLBACKS``,
    ``safety_filter.METRICS``); ``where`` prefixes the field (a filter, or none for the spec's).
    """
    prefix = f"{where}: " if where else ""
    if fallback is not None:
        require(fallback in FALLBACKS, source, f"{prefix}fallback", f"one of {FALLBACKS}", fallback)
    if metric is not None:
        require(metric in METRICS, source, f"{prefix}metric", f"one of {METRICS}", metric)


@dataclass(frozen=True)
class EnsembleRef:
    """A registered ensemble: ``{model: ensemble-<spec>, alias: A}`` (or ``version: N``)."""

    model: str
    alias: str | None = None
    version: int | str | None = None

    @classmethod
    def parse(cls, source: str, name: str, raw) -> EnsembleRef:
        keys = set(raw) if isinstance(raw, dict) else set()
        if (
            "model" not in keys
            or not ({"alias", "version"} & keys)
            or keys - {"model", "alias", "version"}
        ):
            raise SpecError(
                f"{source}: filter {name}: ensemble must be {{model: ensemble-<spec>, alias: A}} "
                f"(or version: N), got {raw!r}"
            )
        return cls(**raw)

    def selector(self) -> dict:
        """``load_ensemble``'s arguments."""
        return {"name": self.model, "alias": self.alias, "version": self.version}


@dataclass(frozen=True)
class Consensus:
    """The consensus aggregation's picks: member keys ``name:version``; M3 is every member."""

    m1: str | None = None
    m2: str | None = None
    unsafe_acc: dict[str, float] | None = None  # each member's unsafe accuracy, by key

    @classmethod
    def parse(cls, source: str, name: str, raw) -> Consensus:
        allowed = {f.name for f in fields(cls)}
        if not isinstance(raw, dict) or set(raw) - allowed:
            raise SpecError(
                f"{source}: filter {name}: consensus must be {{m1: key, m2: key[, unsafe_acc: "
                f"{{key: accuracy}}]}}, got {raw!r}"
            )
        return cls(**raw)


@dataclass(frozen=True)
class Calibration:
    """How ``margin: rate:q`` set a filter's margin: on how many training frames, flagging what."""

    rate: float
    margin: float
    share: float
    frames: int


@dataclass
class FilterSpec:
    """One filter the closed loop drives: a baseline, a learned aggregation of registered
    members, or a registered ensemble. ``fallback`` and ``metric`` default to the spec's.
    """

    name: str  # its row in the tables
    aggregation: str = "none"  # a kind of ``policy.filter_kinds()``
    members: list[dict] | None = None  # member selectors, as an ensembles spec's
    ensemble: EnsembleRef | None = None  # a registered ensemble: {model, alias | version}
    weights: list[float] | None = None  # weighted: one per member
    consensus: Consensus | None = None  # {m1: key, m2: key[, unsafe_acc: {key: acc}]}
    solver: str = "auto"  # the QP's path (qp.available_solvers())
    fallback: str | None = None  # an infeasible QP's control (qp.FALLBACKS)
    metric: str | None = None  # the QP's distance (box, euclidean, longitudinal)
    margin: float | str = 0.0  # rows ask a·u + b >= margin; or rate:q
    correction: str | None = None  # what an intervention sends (default: the kind's first)
    rate: float | str | None = None  # a braking baseline's share of steps, or match:F
    horizon_s: float | None = None  # an oracle's own check of u_ref, held this long
    pools: list[str] | None = None  # one filter per pool (``replicate_pools``)
    replica_of: str | None = None  # set by ``pools:``
    calibration: Calibration | None = field(default=None, repr=False)  # set by rate:q

    @classmethod
    def parse(cls, source: str, raw) -> FilterSpec:
        """A filter from its spec mapping, checked; the errors name ``source`` and the filter."""
        if not isinstance(raw, dict):
            raise SpecError(f"{source}: filters: expected a mapping per filter, got {raw!r}")
        name = raw.get("name")
        require(
            isinstance(name, str) and name.strip() != "",
            source,
            "filters: name",
            "a name for each filter",
            name,
        )
        unknown = set(raw) - USER_KEYS
        if unknown:
            raise SpecError(f"{source}: filter {name}: unknown key(s) {sorted(unknown)}")
        check_types(f"{source}: filter {name}", cls, raw, SpecError)
        values = dict(raw)
        if "ensemble" in values:  # a registered ensemble brings its own aggregation
            values["ensemble"] = EnsembleRef.parse(source, name, values["ensemble"])
            if values.setdefault("aggregation", ENSEMBLE) != ENSEMBLE or "members" in values:
                raise SpecError(
                    f"{source}: filter {name}: an ensemble filter takes its "
                    "members and aggregation from the registered ensemble"
                )
        if values.get("consensus") is not None:
            values["consensus"] = Consensus.parse(source, name, values["consensus"])
        f = cls(**values)
        f.check(source)
        return f

    def check(self, source: str) -> None:
        """What one filter can check alone; ``ClosedLoopSpec.check`` checks the filters together."""
        where = f"filter {self.name}"
        require(
            check_margin(self.margin),
            source,
            f"{where}: margin",
            "a number (rows ask a·u + b >= margin), or rate:q with 0 < q < 1 (the margin "
            "that intervenes on a share q of the training frames)",
            self.margin,
        )
        if self.margin_rate is not None and self.members is None:
            raise SpecError(
                f"{source}: {where}: margin {self.margin} is read from the "
                "members' training frames; it needs members (an ensemble filter "
                "takes a number)"
            )
        if self.correction is not None:
            allowed = corrections_of(self.aggregation)
            require(
                self.correction in allowed,
                source,
                f"{where}: correction",
                f"one of {list(allowed)}"
                if allowed
                else f"no correction on {self.aggregation} (it never intervenes "
                "or picks its own control)",
                self.correction,
            )
        if self.horizon_s is not None:
            h = self.horizon_s
            require(
                self.aggregation in ORACLES and is_number(h) and h > 0,
                source,
                f"{where}: horizon_s",
                f"a positive number of seconds, on an oracle ({', '.join(ORACLES)})",
                h,
            )
        if self.aggregation not in filter_kinds():
            raise SpecError(
                f"{source}: {where}: aggregation {self.aggregation!r} "
                f"is not one of {filter_kinds()}"
            )
        if self.rate is not None and self.match_target is None:
            require(
                is_number(self.rate) and 0 <= self.rate <= 1,
                source,
                f"{where}: rate",
                "a share of steps in [0, 1], or match:F (filter F's own rate)",
                self.rate,
            )
        check_qp_settings(source, where, self.fallback, self.metric)
        require(
            self.solver in available_solvers(),
            source,
            f"{where}: solver",
            f"one of {available_solvers()}",
            self.solver,
        )
        if self.pools is not None:
            self.check_pools(source)

    def check_pools(self, source: str) -> None:
        pools = self.pools
        require(
            isinstance(pools, list)
            and len(pools) >= 2
            and all(isinstance(x, str) for x in pools)
            and len(set(pools)) == len(pools),
            source,
            f"filter {self.name}: pools",
            "a list of two or more distinct pool names",
            pools,
        )
        if self.members is None or self.ensemble is not None:
            raise SpecError(
                f"{source}: filter {self.name}: pools needs members "
                "(each member selector is re-pointed at each pool)"
            )
        chosen = [m for m in self.members if not isinstance(m, dict) or set(m) != {"model"}]
        if chosen:
            raise SpecError(
                f"{source}: filter {self.name}: with pools, members name a model "
                f"only (the pool picks the versions), got {chosen}"
            )

    @property
    def is_baseline(self) -> bool:
        """No learned members: the no-perception, learned-risk and oracle baselines."""
        return self.aggregation in BASELINES

    @property
    def is_oracle(self) -> bool:
        return self.aggregation in ORACLES

    @property
    def chosen_correction(self) -> str | None:
        """Its correction: its own, else its kind's default (the first it may name)."""
        allowed = corrections_of(self.aggregation)
        return self.correction or (allowed[0] if allowed else None)

    @property
    def match_target(self) -> str | None:
        """The filter whose intervention rate this one takes (``rate: match:F``), or None."""
        rate = str(self.rate) if self.rate is not None else ""
        return rate.removeprefix(MATCH) if rate.startswith(MATCH) else None

    @property
    def margin_rate(self) -> float | None:
        return margin_rate(self.margin)

    def braking_rate(self, matched: dict[str, dict[str, float]]) -> dict[str, float] | float:
        """Its share of steps: its matched target's on each split (``rate: match:F``:
        ``{"ind": .., "ood": .., "all": ..}``, from ``matched``), else its own number.
        """
        if self.name in matched:
            return matched[self.name]
        return float(self.rate) if self.rate is not None else DEFAULT_BRAKING_RATE

    def aggregator(self, keys: list[str]):
        """The registry's aggregator for a learned filter over members ``keys``.

        ``weighted`` takes ``weights`` (one per member, for example a fitted ensemble's);
        ``consensus`` takes ``consensus: {m1: key, m2: key[, unsafe_acc: {key: accuracy}]}``
        with member keys ``name:version``, and M3 is the majority of every member.
        """
        kind = ALIASES.get(self.aggregation, self.aggregation)
        if kind == "weighted":
            if len(self.weights or []) != len(keys):
                raise SpecError(
                    f"filter {self.name}: weighted needs {len(keys)} weights (one per member "
                    f"{keys}), got {self.weights}"
                )
            return create_aggregator("weighted", weights=self.weights)
        if kind == "consensus":
            c = self.consensus or Consensus()
            missing = [k for k in (c.m1, c.m2) if k not in keys]
            if missing:
                raise SpecError(
                    f"filter {self.name}: consensus m1 and m2 must be member keys of the "
                    f"filter ({keys}); not found: {missing}"
                )
            return create_aggregator(
                "consensus", m1=c.m1, m2=c.m2, m3=keys, unsafe_acc=c.unsafe_acc
            )
        return create_aggregator(kind)


# what a spec may set; ``calibration`` is the operating point's record, never the user's
USER_KEYS = {f.name for f in fields(FilterSpec)} - {"calibration"}

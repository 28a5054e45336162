"""Ensembles of registered members: aggregators behind one registry, metrics, the paper's tables.

``create_aggregator("majority")`` builds one; an aggregator turns the stacked outputs of N
members (``Outputs``) into state and action decisions, and, where it is affine, into values.
"""

from __future__ import annotations

from lit_safety.registry import Registry

AGGREGATORS = Registry("aggregator")


def _load_all() -> None:
    from lit_safety.ensembles import averaging, consensus, voting  # noqa: F401  (register)


def create_aggregator(name: str, **kwargs):
    _load_all()
    return AGGREGATORS.create(name, **kwargs)


def aggregator_names() -> list[str]:
    _load_all()
    return AGGREGATORS.names()

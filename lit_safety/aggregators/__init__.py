"""Ensemble aggregators behind one registry: ``create_aggregator("majority")``.

An aggregator is one file in this folder that registers an ``Aggregator`` subclass with
``@AGGREGATORS.register("name")``: it turns the stacked outputs of N members (``Outputs``) into
decisions for the tables (``decide``) and into QP constraints for the filter (``select``).
"""

from __future__ import annotations

from lit_safety.registry import AGGREGATORS

__all__ = ["AGGREGATORS", "aggregator_names", "create_aggregator"]


def create_aggregator(name: str, **kwargs):
    return AGGREGATORS.create(name, **kwargs)


def aggregator_names() -> list[str]:
    return AGGREGATORS.names()


def aggregator_title(name: str) -> str:
    """A registered aggregator's name in the tables (its ``title``, else its registry name)."""
    return AGGREGATORS.get(name).title or name

"""Member training methods behind one registry: ``create_method("idbf", **hparams)``.

A method is one file in this folder that registers a ``SafetyTask`` subclass with
``@METHODS.register("name")``; the registry imports the folder's modules on first use.
"""

from __future__ import annotations

from lit_safety.errors import UnknownName
from lit_safety.registry import METHODS

__all__ = ["METHODS", "create_method", "method_class", "method_names"]


def method_class(name: str):
    return METHODS.get(name)


def create_method(name: str, **hparams):
    """Build a registered method; unknown hyper-parameters are an error that lists the known."""
    cls = method_class(name)
    known = cls.hyperparameter_names()
    unknown = sorted(set(hparams) - set(known))
    if unknown:
        raise UnknownName(
            f"unknown hyper-parameter(s) {unknown} for method {name!r}; known: {sorted(known)}"
        )
    return cls(**hparams)


def method_names() -> list[str]:
    return METHODS.names()

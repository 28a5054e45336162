"""Member training methods behind one registry: ``create_method("idbf", **hparams)``."""

from __future__ import annotations

from lit_safety.registry import Registry

METHODS = Registry("method")


def _load_all() -> None:
    from lit_safety.methods import dh, idbf, sablas  # noqa: F401  (register)


def method_class(name: str):
    _load_all()
    return METHODS.get(name)


def create_method(name: str, **hparams):
    """Build a registered method; unknown hyper-parameters are an error that lists the known."""
    cls = method_class(name)
    known = cls.hyperparameter_names()
    unknown = sorted(set(hparams) - set(known))
    if unknown:
        raise KeyError(
            f"unknown hyper-parameter(s) {unknown} for method {name!r}; known: {sorted(known)}"
        )
    return cls(**hparams)


def method_names() -> list[str]:
    _load_all()
    return METHODS.names()

"""The three registries (backbones, member methods, aggregators), in the manner of timm's.

A plugin is one file: a module in the registry's package that decorates its class with
``@METHODS.register("name")``. The package's modules are imported on first use (no import
lists to edit), and so are the modules named by the ``lit_safety.<kind>s`` entry points of
installed distributions, so that a plugin can also live in a package of its own.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

from lit_safety.errors import UnknownName


class Registry:
    def __init__(self, kind: str, package: str):
        self.kind, self.package = kind, package
        self._entries: dict[str, Any] = {}
        self._discovered = False

    def register(self, name: str) -> Callable[[Any], Any]:
        def add(obj: Any) -> Any:
            known = self._entries.get(name)
            if known is not None and _path(known) != _path(obj):  # a module imported twice is not
                raise ValueError(f"{self.kind} {name!r} is registered twice")
            self._entries[name] = obj
            if isinstance(obj, type):
                obj.registered_name = name  # so an instance can say which entry built it
            return obj

        return add

    def discover(self) -> None:
        """Import every module of the package and every entry-point plugin, once."""
        if self._discovered:
            return
        self._discovered = True
        package = importlib.import_module(self.package)
        for info in pkgutil.iter_modules(package.__path__):
            if not info.name.startswith("_"):
                importlib.import_module(f"{self.package}.{info.name}")
        for ep in entry_points(group=f"lit_safety.{self.kind}s"):
            importlib.import_module(ep.value)

    def get(self, name: str) -> Any:
        self.discover()
        if name not in self._entries:
            known = ", ".join(sorted(self._entries)) or "none"
            raise UnknownName(f"unknown {self.kind} {name!r}; known: {known}")
        return self._entries[name]

    def create(self, name: str, **kwargs: Any) -> Any:
        return self.get(name)(**kwargs)

    def names(self) -> list[str]:
        self.discover()
        return sorted(self._entries)

    def __contains__(self, name: str) -> bool:
        self.discover()
        return name in self._entries


def _path(obj: Any) -> str:
    return f"{obj.__module__}.{obj.__qualname__}"


BACKBONES = Registry("backbone", "lit_safety.backbones")
METHODS = Registry("method", "lit_safety.methods")
AGGREGATORS = Registry("aggregator", "lit_safety.aggregators")

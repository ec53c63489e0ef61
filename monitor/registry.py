"""Plugins by entry point: built-in ones are registered in pyproject.toml exactly as a
third-party package would register its own."""

from __future__ import annotations

from functools import lru_cache
from importlib.metadata import entry_points
from typing import Any

from .errors import ConfigError

GROUPS = ("uavmon.classifiers", "uavmon.predictors",
          "uavmon.sinks", "uavmon.sources")


@lru_cache(maxsize=None)
def available(group: str) -> dict[str, Any]:
    """Name → entry point of every plugin registered in ``group``."""
    return {ep.name: ep for ep in entry_points(group=group)}


def load(group: str, name: str) -> Any:
    """The factory registered as ``name`` in ``group``; ConfigError names the choices."""
    eps = available(group)
    if name not in eps:
        choices = ", ".join(sorted(eps)) or "none installed"
        raise ConfigError(f"unknown {group.split('.')[-1][:-1]} plugin {name!r} (choices: {choices})")
    return eps[name].load()


def create(group: str, name: str, options: dict | None = None) -> Any:
    """A new instance of plugin ``name`` built with its config options."""
    factory = load(group, name)
    try:
        return factory(**(options or {}))
    except TypeError as e:
        raise ConfigError(f"plugin {name!r}: bad options {options!r}: {e}") from e

"""The task registry: tasks found through the entry-point group ``bandprec.tasks`` or registered by a call."""

from __future__ import annotations

import importlib.metadata
import warnings
from typing import Any

from bandprec.errors import ConfigError
from bandprec.tasks.task import Task, TaskFactory

__all__ = ["ENTRY_POINT_GROUP", "UnknownTaskError", "available_tasks", "load_task", "plugin_failed", "register_task"]

ENTRY_POINT_GROUP = "bandprec.tasks"

_registry: dict[str, TaskFactory] = {}
_descriptions: dict[str, str] = {}
_failed: dict[str, str] = {}  # task name → why its plugin failed to load (warned about once)
_warned_modules: set[str] = set()  # plugin modules already warned about (a task and a command share one)


def plugin_failed(kind: str, name: str, value: str, exc: BaseException) -> str:
    """Warn once per plugin module that an entry point failed to load; returns the reason, one line."""
    reason = f"{type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}".rstrip(": ")
    module = value.split(":", 1)[0]
    if module not in _warned_modules:
        _warned_modules.add(module)
        warnings.warn(f"{kind} plugin {name!r} ({value}) failed to load ({reason}); it is skipped", stacklevel=3)
    return reason


class UnknownTaskError(ConfigError):
    """No task of that name is registered or installed."""


def register_task(name: str, factory: TaskFactory, *, description: str | None = None) -> None:
    """Register a task under ``name``; ``factory(**options)`` must return a :class:`Task`."""
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"a task name must be an identifier, got {name!r}")
    if not callable(factory):
        raise ValueError(f"the factory of task {name!r} is not callable")
    _registry[name] = factory
    _descriptions[name] = description if description is not None else (getattr(factory, "description", "") or "")


def _discover() -> None:
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in _registry or ep.name in _failed:
            continue
        try:
            factory = ep.load()
        except Exception as exc:  # a broken plugin must not take the others down
            _failed[ep.name] = plugin_failed("task", ep.name, ep.value, exc)
            continue
        register_task(ep.name, factory)


def available_tasks() -> dict[str, str]:
    """Registered and installed tasks: name → one-line description."""
    _discover()
    return {name: _descriptions[name] for name in sorted(_registry)}


def load_task(name: str, **options: Any) -> Task:
    """A new instance of the task ``name`` with ``options``."""
    known = available_tasks()
    if name not in _registry:
        if name in _failed:
            raise UnknownTaskError(f"the plugin of task {name!r} failed to load: {_failed[name]}")
        listing = ", ".join(known) or "none"
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {listing}")
    task = _registry[name](**options)
    if not isinstance(task, Task):
        raise ValueError(f"the factory of task {name!r} returned {type(task).__name__}, not a bandprec.Task")
    return task

"""The task-plugin protocol and registry.

A task says what to learn: its robot and time grid, a sampler of task inputs a, the
model a ↦ trajectory q_θ(a) (free to own voluntary parameters such as a learnable start
configuration, Sec. 1.2), the task loss as named terms on the layer's ``q_out``, the
weights of all terms (schedules may change them per step), and its evaluation. Tasks
are found through the entry-point group ``bandprec.tasks`` or registered by
:func:`register_task`.
"""

from __future__ import annotations

import importlib.metadata
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from .residuals import Residual
from .robot import Robot

__all__ = [
    "ENTRY_POINT_GROUP",
    "Task",
    "TaskFactory",
    "Trajectory",
    "UnknownTaskError",
    "available_tasks",
    "load_task",
    "register_task",
]

ENTRY_POINT_GROUP = "bandprec.tasks"

#: The paper's weights of the dynamics terms (Sec. 5.4): α_τ = 1, α_τ* = 1, α_q̇* = 5.
PAPER_DYNAMICS_WEIGHTS: dict[str, float] = {"torque": 1.0, "torque_limit": 1.0, "velocity_limit": 5.0}


@dataclass
class Trajectory:
    """What a task's model returns: the free knots, the start knots, and anything the loss needs.

    ``q`` is ``[B, T, D]`` (q_1..q_T), ``q_start`` ``[B, 2, D]`` or ``[B, D]`` (at rest),
    both float64; ``extras`` holds task quantities (e.g. a catch time) for the task loss.
    """

    q: torch.Tensor
    q_start: torch.Tensor
    extras: dict[str, torch.Tensor] = field(default_factory=dict)


class Task(ABC):
    """A learning task: subclass it and register the subclass (or a factory) under a name.

    The trainer calls, per step: :meth:`sample`, the model, the dynamics layer on
    ``(q, q_start)``, :meth:`loss_terms` on its ``q_out``, and weights every term with
    :meth:`weights`; the total is Σ weight·term.mean(). After the optimizer step it
    calls :meth:`after_step` (schedules). Options come from the run's config.
    """

    #: One line for ``bandprec tasks``.
    description: str = ""
    #: Options a config may set, with their defaults.
    default_options: Mapping[str, Any] = {}
    #: Trainer settings this task prefers (``bandprec.train.TrainConfig`` fields).
    default_train: Mapping[str, Any] = {}

    def __init__(self, **options: Any) -> None:
        unknown = set(options) - set(self.default_options)
        if unknown:
            raise ValueError(
                f"unknown options {sorted(unknown)} for task {type(self).__name__}; known: {sorted(self.default_options)}"
            )
        self.options: dict[str, Any] = {**self.default_options, **options}

    # -- what the task is -------------------------------------------------------------
    @property
    @abstractmethod
    def robot(self) -> Robot:
        """The robot whose dynamics the trajectories obey."""

    @property
    @abstractmethod
    def dt(self) -> float:
        """Knot spacing ΔT in seconds."""

    @abstractmethod
    def sample(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        """A batch of task inputs a, drawn with ``generator`` only (for reproducible runs)."""

    @abstractmethod
    def build_model(self) -> nn.Module:
        """A fresh model mapping task inputs to a :class:`Trajectory`."""

    @abstractmethod
    def loss_terms(self, inputs: torch.Tensor, trajectory: Trajectory, q_out: torch.Tensor) -> dict[str, torch.Tensor]:
        """The unweighted task-loss terms, each ``[B]``, computed on the layer's ``q_out``."""

    @abstractmethod
    def test_inputs(self) -> torch.Tensor:
        """The fixed test set of task inputs."""

    @abstractmethod
    def evaluate(self, model: nn.Module, inputs: torch.Tensor) -> dict[str, float]:
        """Metrics of a trained model on ``inputs`` (e.g. :meth:`test_inputs`)."""

    # -- schedules and optimizer groups (optional) -------------------------------------
    def weights(self, step: int) -> dict[str, float]:
        """Weight of every term (dynamics and task) at ``step``; every term needs one.

        The default gives only the paper's dynamics weights (Sec. 5.4): a task with loss
        terms must override it.
        """
        return dict(PAPER_DYNAMICS_WEIGHTS)

    def residuals(self) -> list[Residual] | None:
        """The dynamics layer's residual terms; ``None`` (default): the paper's three (eqs. 7, 9, 10)."""
        return None

    def task_residuals(self) -> list[Residual]:
        """Task-loss terms in residual form to add to the layer (e.g. :class:`bandprec.FramePosition`
        with ``gradient=False``: the curvature of a task term in H). They read ``trajectory.extras``
        as their data; every one needs a weight in :meth:`weights`. Default: none."""
        return []

    def param_groups(self, model: nn.Module) -> list[dict[str, Any]]:
        """Optimizer parameter groups; a group's ``lr_scale`` multiplies the trainer's learning rate."""
        return [{"params": list(model.parameters())}]

    def after_step(self, step: int, terms: Mapping[str, float], optimizer: torch.optim.Optimizer) -> None:
        """Called after each optimizer step with the batch means of all terms (e.g. to blend weights)."""

    def log_values(self, model: nn.Module) -> dict[str, float]:
        """Extra numbers to log after each step (e.g. a learned parameter), as columns ``x_<key>``; default none."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        """Schedule state to checkpoint (plain Python numbers, lists and dicts)."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`."""


TaskFactory = Callable[..., Task]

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


class UnknownTaskError(ValueError):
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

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
import math
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from .errors import ConfigError
from .residuals import Residual
from .robot import Robot
from .schedule import Schedule

__all__ = [
    "ENTRY_POINT_GROUP",
    "PAPER_DYNAMICS_WEIGHTS",
    "Option",
    "Schedule",
    "Task",
    "TaskFactory",
    "Trajectory",
    "UnknownTaskError",
    "available_tasks",
    "load_task",
    "option_problems",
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


_TYPE_NAMES: dict[type, str] = {
    bool: "true or false", int: "an integer", float: "a number", str: "a string", list: "a list", dict: "a mapping",
}


def _is(value: Any, kind: type) -> bool:
    """Whether ``value`` is of the option type ``kind`` (see :class:`Option`)."""
    if kind is object:
        return True
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is list:
        return isinstance(value, (list, tuple))
    if kind is dict:
        return isinstance(value, Mapping)
    return isinstance(value, kind)


@dataclass(frozen=True)
class Option:
    """The declared type and bounds of a task option, or of an item or a key inside one.

    ``type``: ``bool``, ``int``, ``float`` (an int is accepted too; finite unless ``finite`` is
    false), ``str``, ``list``
    (a list or tuple), ``dict`` (a mapping with string keys), another class, a tuple of these,
    or ``object`` (anything). A bool is never an int or a float. ``low``/``high``: inclusive
    bounds of a number, ``above``: an exclusive lower bound; ``choices``: the allowed values;
    ``none``: None (JSON null) is allowed too. A list: ``length`` (exact, or ``(min, max)``) and
    ``item`` (the spec of every item). A mapping: ``fields`` (the spec of each key; other keys are
    refused, and all must be present except those in ``optional``, or all if ``optional`` is True)
    or ``values`` (the spec of every value, any keys). ``check``: a last test on a value that
    passed the others, returning a problem (completing "NAME ...") or None.
    """

    type: type | tuple[type, ...] = object
    low: float | None = None
    high: float | None = None
    above: float | None = None
    choices: tuple[Any, ...] | None = None
    none: bool = False
    length: int | tuple[int, int] | None = None
    item: Option | None = None
    fields: Mapping[str, Option] | None = None
    optional: bool | tuple[str, ...] = ()
    values: Option | None = None
    check: Callable[[Any], str | None] | None = None
    finite: bool = True

    @classmethod
    def like(cls, default: Any) -> Option:
        """The loose spec inferred from a default (for options a task declares no spec for): the
        default's kind (a bool, a number, a string, a list, a mapping); a default of None allows anything."""
        for kind in (bool, float, str, list, dict):
            if default is not None and _is(default, kind):
                return cls(kind, finite=False)
        return cls()

    def describe(self) -> str:
        """What a valid value is, in words ("an integer in [1, 2000]")."""
        kinds = self.type if isinstance(self.type, tuple) else (self.type,)
        if self.choices is not None:
            text = f"one of {list(self.choices)}"
        else:
            text = " or ".join(_TYPE_NAMES.get(k, "anything" if k is object else f"a {k.__name__}") for k in kinds)
        if self.low is not None and self.high is not None:
            text += f" in [{self.low:g}, {self.high:g}]"
        elif self.low is not None:
            text += f" ≥ {self.low:g}"
        elif self.high is not None:
            text += f" ≤ {self.high:g}"
        if self.above is not None:
            text += f" > {self.above:g}"
        if isinstance(self.length, int):
            text += f" of {self.length} items"
        elif self.length is not None:
            text += f" of {self.length[0]} to {self.length[1]} items"
        return text + (", or null" if self.none else "")

    def problems(self, name: str, value: Any) -> list[str]:
        """One line per way ``value`` violates the spec, each naming ``name`` (``a.b`` and ``a[2]`` inside)."""
        if value is None:
            return [] if self.none or self.type is object else [f"{name} must be {self.describe()}, got None"]
        kinds = self.type if isinstance(self.type, tuple) else (self.type,)
        if not any(_is(value, k) for k in kinds):
            return [f"{name} must be {self.describe()}, got {value!r} ({type(value).__name__})"]
        if self.choices is not None and not any(value == c and type(value) is type(c) for c in self.choices):
            return [f"{name} must be {self.describe()}, got {value!r}"]
        if any(k in (int, float) for k in kinds) and _is(value, float) and (
            (self.finite and not math.isfinite(value))
            or (self.low is not None and value < self.low)
            or (self.high is not None and value > self.high)
            or (self.above is not None and not value > self.above)
        ):
            return [f"{name} must be {self.describe()}, got {value!r}"]
        out: list[str] = []
        if _is(value, list) and not isinstance(value, str):
            n = len(value)
            lo, hi = (self.length, self.length) if isinstance(self.length, int) else (self.length or (0, math.inf))
            if not lo <= n <= hi:
                return [f"{name} must be {self.describe()}, got {n} items: {list(value)!r}"]
            if self.item is not None:
                for i, x in enumerate(value):
                    out += self.item.problems(f"{name}[{i}]", x)
        if _is(value, dict):
            out += self._mapping_problems(name, value)
        if not out and self.check is not None:
            problem = self.check(value)
            if problem:
                out.append(f"{name} {problem}")
        return out

    def _mapping_problems(self, name: str, value: Mapping[Any, Any]) -> list[str]:
        bad = sorted(repr(k) for k in value if not isinstance(k, str))
        if bad:
            return [f"{name} must have string keys, got {', '.join(bad)}"]
        out: list[str] = []
        if self.fields is not None:
            unknown = sorted(set(value) - set(self.fields))
            if unknown:
                out.append(f"unknown {name} option(s) {unknown}; known: {sorted(self.fields)}")
            optional = set(self.fields) if self.optional is True else set(self.optional or ())
            missing = sorted(set(self.fields) - set(value) - optional)
            if missing:
                out.append(f"{name} lacks {missing} (it needs {sorted(set(self.fields) - optional)})")
            for key, spec in self.fields.items():
                if key in value:
                    out += spec.problems(f"{name}.{key}", value[key])
        if self.values is not None:
            for key, x in value.items():
                out += self.values.problems(f"{name}.{key}", x)
        return out


def option_problems(schema: Mapping[str, Option], options: Mapping[str, Any]) -> list[str]:
    """The problems of ``options`` against ``schema``, one line each (options without a spec are not checked)."""
    out: list[str] = []
    for key, value in options.items():
        if key in schema:
            out += schema[key].problems(key, value)
    return out


class Task(ABC):
    """A learning task: subclass it and register the subclass (or a factory) under a name.

    The trainer calls, per step: :meth:`sample`, the model, the dynamics layer on
    ``(q, q_start)``, :meth:`loss_terms` on its ``q_out``, and weights every term with the
    weights of the run's :meth:`schedule`; the total is Σ weight·term.mean(). After the
    optimizer step it updates the schedule. Options come from the run's config.
    """

    #: One line for ``bandprec tasks``.
    description: str = ""
    #: Options a config may set, with their defaults.
    default_options: Mapping[str, Any] = {}
    #: The declared type and bounds of options (name → :class:`Option`), checked by ``__init__``;
    #: an option without one is checked against its default's kind only (:meth:`Option.like`).
    options_schema: Mapping[str, Option] = {}
    #: Trainer settings this task prefers (``bandprec.train.TrainConfig`` fields).
    default_train: Mapping[str, Any] = {}
    #: The units of the task's loss terms, shown in the progress bar (e.g. ``{"position": "m²"}``; none: no unit).
    term_units: Mapping[str, str] = {}

    def __init__(self, **options: Any) -> None:
        name = type(self).__name__
        problems = []
        unknown = set(options) - set(self.default_options)
        if unknown:
            problems.append(f"unknown options {sorted(unknown)} for task {name}; known: {sorted(self.default_options)}")
        merged = {**self.default_options, **{k: v for k, v in options.items() if k not in unknown}}
        problems += [f"task {name}: {p}" for p in option_problems(self.option_specs(), merged)]
        if problems:
            raise ConfigError("\n".join(problems))
        self.options: dict[str, Any] = merged

    @classmethod
    def option_specs(cls) -> dict[str, Option]:
        """The spec of every option: the declared ones (``options_schema``), else inferred from the default."""
        return {k: cls.options_schema.get(k) or Option.like(v) for k, v in cls.default_options.items()}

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
    def schedule(self) -> Schedule:
        """A fresh :class:`~bandprec.schedule.Schedule` for a run: the weight of every term (dynamics and task)
        and the learning-rate factors of the parameter groups, per step; the trainer checkpoints its state.

        The default gives only the paper's dynamics weights (Sec. 5.4): a task with loss terms must override it.
        """
        return Schedule(PAPER_DYNAMICS_WEIGHTS)

    def residuals(self) -> list[Residual] | None:
        """The dynamics layer's residual terms; ``None`` (default): the paper's three (eqs. 7, 9, 10)."""
        return None

    def task_residuals(self) -> list[Residual]:
        """Task-loss terms in residual form to add to the layer (e.g. :class:`bandprec.FramePosition`
        with ``gradient=False``: the curvature of a task term in H). They read ``trajectory.extras``
        as their data; every one needs a weight in the schedule's weights. Default: none."""
        return []

    def param_groups(self, model: nn.Module) -> list[dict[str, Any]]:
        """Optimizer parameter groups; a group's ``"name"`` is what the schedule's ``lr_factors`` refer to."""
        return [{"params": list(model.parameters())}]

    def log_values(self, model: nn.Module) -> dict[str, float]:
        """Extra numbers to log after each step (e.g. a learned parameter), as columns ``x_<key>``; default none."""
        return {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        removed = sorted(set(REMOVED_HOOKS) & set(vars(cls)))
        if removed:
            raise TypeError(
                f"task class {cls.__name__} defines {', '.join(removed)}, hooks of an older bandprec that the trainer "
                "no longer calls: return a bandprec.Schedule from schedule() instead (its weights(step), "
                "lr_factors(step), update(step, terms), state_dict(); docs/plugins.md, 'Schedules')"
            )


#: Task hooks replaced by :meth:`Task.schedule` (a class defining one is refused rather than silently ignored).
REMOVED_HOOKS = ("weights", "after_step", "state_dict", "load_state_dict")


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

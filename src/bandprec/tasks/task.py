"""The task-plugin protocol: :class:`Task` and what its model returns, :class:`Trajectory`.

A task says what to learn: its robot and time grid, a sampler of task inputs a, the
model a ↦ trajectory q_θ(a) (free to own voluntary parameters such as a learnable start
configuration, Sec. 1.2), the task loss as named terms on the layer's ``q_out``, the
weights of all terms (schedules may change them per step), and its evaluation. Tasks
are found through the entry-point group ``bandprec.tasks`` or registered by
:func:`register_task`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from bandprec.errors import ConfigError
from bandprec.model.robot import Robot
from bandprec.residuals.base import Residual
from bandprec.residuals.dynamics_terms import PAPER_DYNAMICS_WEIGHTS
from bandprec.tasks.metrics import limit_ratios
from bandprec.tasks.options import Option, option_problems
from bandprec.tasks.schedule import Schedule

__all__ = ["PAPER_DYNAMICS_WEIGHTS", "REMOVED_HOOKS", "Task", "TaskFactory", "Trajectory"]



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

    Three methods are required: :meth:`sample` (task inputs a), :meth:`build_model` (a ↦ :class:`Trajectory`)
    and :meth:`loss_terms` (the task loss on the layer's ``q_out``); the robot and the knot spacing come from
    the constructor (``super().__init__(robot, 0.008, **options)``). Everything else has a default: a
    constant schedule from :attr:`term_weights` and the paper's dynamics weights, a test set drawn by
    :meth:`sample` from a fixed seed, an evaluation of every loss term and of the limits.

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
    #: Trainer settings this task prefers (``bandprec.training.train.TrainConfig`` fields).
    default_train: Mapping[str, Any] = {}
    #: The units of the task's loss terms, shown in the progress bar (e.g. ``{"position": "m²"}``; none: no unit).
    term_units: Mapping[str, str] = {}
    #: The weight of each task loss term in the default :meth:`schedule` (with the paper's dynamics weights).
    term_weights: Mapping[str, float] = {}
    #: The size of the default test set (:meth:`test_inputs`).
    test_size: int = 64

    def __init__(self, robot: Robot | None = None, dt: float = 0.008, /, **options: Any) -> None:
        """``robot`` and ``dt`` (s; positional, so that options may use those names) are what :attr:`robot` and
        :attr:`dt` give (a subclass may instead define those properties itself); ``options`` are checked
        against :attr:`default_options` and the schema."""
        name = type(self).__name__
        if robot is not None and not isinstance(robot, Robot):
            raise TypeError(f"task {name}: robot must be a bandprec.Robot, got {type(robot).__name__}")
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"task {name}: dt must be a positive number of seconds, got {dt!r}")
        self._robot, self._dt = robot, float(dt)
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
    def robot(self) -> Robot:
        """The robot whose dynamics the trajectories obey (the constructor's ``robot``)."""
        if getattr(self, "_robot", None) is None:
            raise TypeError(
                f"task {type(self).__name__} has no robot: pass it to Task.__init__ (super().__init__(robot, ...)) "
                "or define the property robot"
            )
        return self._robot

    @property
    def dt(self) -> float:
        """Knot spacing ΔT in seconds (the constructor's ``dt``, default 0.008: 125 Hz)."""
        return getattr(self, "_dt", 0.008)

    @abstractmethod
    def sample(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        """A batch of task inputs a, drawn with ``generator`` only (for reproducible runs)."""

    @abstractmethod
    def build_model(self) -> nn.Module:
        """A fresh model mapping task inputs to a :class:`Trajectory`."""

    @abstractmethod
    def loss_terms(self, inputs: torch.Tensor, trajectory: Trajectory, q_out: torch.Tensor) -> dict[str, torch.Tensor]:
        """The unweighted task-loss terms, each ``[B]``, computed on the layer's ``q_out``."""

    # -- evaluation (optional) ----------------------------------------------------------
    def test_inputs(self) -> torch.Tensor:
        """The fixed test set of task inputs; default: :attr:`test_size` inputs of :meth:`sample` with seed 0."""
        return self.sample(self.test_size, torch.Generator().manual_seed(0))

    def evaluate(self, model: nn.Module, inputs: torch.Tensor) -> dict[str, float]:
        """Metrics of a trained model on ``inputs`` (e.g. :meth:`test_inputs`). Default: the mean of every task
        loss term, and how close the plans come to the torque and velocity limits (largest ratio to the
        limit, plans over it; :func:`bandprec.tasks.metrics.limit_ratios`)."""
        with torch.no_grad():
            trajectory = model(inputs)
            terms = self.loss_terms(inputs, trajectory, trajectory.q)
            torque, velocity = limit_ratios(self.robot, self.dt, trajectory.q, trajectory.q_start)
        out = {f"{name}_mean": float(value.mean()) for name, value in terms.items()}
        out |= {
            "test_inputs": len(inputs), "max_torque_ratio": float(torque.max()), "max_velocity_ratio": float(velocity.max()),
            "torque_limit_exceeded": int((torque > 1).sum()), "velocity_limit_exceeded": int((velocity > 1).sum()),
        }
        return out

    # -- schedules and optimizer groups (optional) -------------------------------------
    def schedule(self) -> Schedule:
        """A fresh :class:`~bandprec.tasks.schedule.Schedule` for a run: the weight of every term (dynamics and task)
        and the learning-rate factors of the parameter groups, per step; the trainer checkpoints its state.

        The default is constant: the paper's dynamics weights (Sec. 5.4) and :attr:`term_weights`.
        """
        return Schedule({**PAPER_DYNAMICS_WEIGHTS, **self.term_weights})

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
        removed = sorted(k for k in set(REMOVED_HOOKS) & set(vars(cls)) if callable(vars(cls)[k]))
        if removed:
            raise TypeError(
                f"task class {cls.__name__} defines {', '.join(removed)}, hooks of an older bandprec that the trainer "
                "no longer calls: return a bandprec.Schedule from schedule() instead (its weights(step), "
                "lr_factors(step), update(step, terms), state_dict(); docs/plugins.md, 'Schedules')"
            )


#: Task hooks replaced by :meth:`Task.schedule` (a class defining one is refused rather than silently ignored).
REMOVED_HOOKS = ("weights", "after_step", "state_dict", "load_state_dict")


TaskFactory = Callable[..., Task]

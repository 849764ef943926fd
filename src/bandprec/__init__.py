"""bandprec: learn robot trajectories directly from the model-based trajectory loss.

The robot dynamics block (:class:`DynamicsLayer`) returns the dynamic losses and a copy
of the trajectory; its backward multiplies the whole gradient by the inverse of the
banded Gauss–Newton matrix of the dynamic loss (Hasselbring, Frese, Röfer, Sec. 4).
"""

import os as _os
import sys as _sys

# Idle OpenMP threads (PyTorch's, Pinocchio's) otherwise spin for milliseconds after each
# parallel region and steal cores. OpenMP reads this once, when torch or pinocchio is first
# imported: so only then, and only unless set. The layer does not depend on it (its torch
# products run on one thread, the compiled kernels use no OpenMP); the rest of a step may.
if "torch" not in _sys.modules and "pinocchio" not in _sys.modules:
    _os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from . import band, dynamics, errors, kernels, memory, metrics, robots, schedule, stencil, tasks, workers
from .band import NotPositiveDefiniteError
from .errors import BandprecError, CheckpointError, ConfigError, CorruptFileError, DivergenceError, WriteError
from .kinematics import Kinematics
from .layer import DynamicsLayer, StartGradient
from .residuals import (
    Residual,
    ResidualContext,
    RowScaled,
    TerminalBraking,
    TorqueEffort,
    TorqueLimit,
    VelocityLimit,
    default_residuals,
)
from .robot import Robot
from .schedule import Schedule
from .solver import Solution, solve
from .task_terms import FrameAxis, FramePosition, FrameVelocity
from .tasks import Task, Trajectory, available_tasks, load_task, register_task
from .trust_region import TrustRegion

memory.keep_freed_memory()

__version__ = "0.1.0"

__all__ = [
    "BandprecError",
    "CheckpointError",
    "ConfigError",
    "CorruptFileError",
    "DivergenceError",
    "DynamicsLayer",
    "FrameAxis",
    "FramePosition",
    "FrameVelocity",
    "Kinematics",
    "NotPositiveDefiniteError",
    "Residual",
    "ResidualContext",
    "Robot",
    "RowScaled",
    "Schedule",
    "Solution",
    "StartGradient",
    "Task",
    "TerminalBraking",
    "TorqueEffort",
    "TorqueLimit",
    "Trajectory",
    "TrustRegion",
    "VelocityLimit",
    "WriteError",
    "available_tasks",
    "band",
    "default_residuals",
    "dynamics",
    "errors",
    "kernels",
    "load_task",
    "memory",
    "metrics",
    "register_task",
    "robots",
    "schedule",
    "solve",
    "stencil",
    "tasks",
    "workers",
]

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

from bandprec import errors, layer, linalg, model, residuals, tasks, training
from bandprec._compat import install_aliases as _install_aliases
from bandprec._native import kernels, memory
from bandprec.errors import BandprecError, CheckpointError, ConfigError, CorruptFileError, DivergenceError, WriteError
from bandprec.layer import workers
from bandprec.layer.backward import StartGradient
from bandprec.layer.dynamics_layer import DynamicsLayer
from bandprec.linalg import band
from bandprec.linalg.band import NotPositiveDefiniteError
from bandprec.linalg.trust_region import TrustRegion
from bandprec.model import dynamics, robots
from bandprec.model.kinematics import Kinematics
from bandprec.model.robot import Robot
from bandprec.residuals import stencil
from bandprec.residuals.base import Residual, ResidualContext, RowScaled
from bandprec.residuals.dynamics_terms import TerminalBraking, TorqueEffort, TorqueLimit, VelocityLimit, default_residuals
from bandprec.residuals.frame_terms import FrameAxis, FramePosition, FrameVelocity
from bandprec.solver import Solution, solve
from bandprec.tasks import metrics, schedule
from bandprec.tasks.registry import available_tasks, load_task, register_task
from bandprec.tasks.schedule import Schedule
from bandprec.tasks.task import Task, Trajectory

_install_aliases()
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
    "layer",
    "linalg",
    "load_task",
    "memory",
    "metrics",
    "model",
    "register_task",
    "residuals",
    "robots",
    "schedule",
    "solve",
    "stencil",
    "tasks",
    "training",
    "workers",
]

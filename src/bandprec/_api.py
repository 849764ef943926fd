"""The public API's homes: what ``bandprec/__init__.py`` loads on the first use of any public name (PEP 562).

Its ``__all__`` is the package's; this module only imports the names from where they live.
"""

from __future__ import annotations

from bandprec import errors, layer, linalg, model, residuals, tasks, training
from bandprec._native import kernels, memory
from bandprec._native.memory import keep_freed_memory
from bandprec.errors import (
    BandprecError,
    CheckpointError,
    ConfigError,
    ConvergenceWarning,
    CorruptFileError,
    DivergenceError,
    WriteError,
)
from bandprec.layer import workers
from bandprec.layer.backward import StartGradient
from bandprec.layer.dynamics_layer import DynamicsLayer
from bandprec.layer.step_memory import StepMemory
from bandprec.linalg import band
from bandprec.linalg.band import NotPositiveDefiniteError
from bandprec.linalg.trust_region import TrustRegion
from bandprec.model import dynamics, robots
from bandprec.model.kinematics import Kinematics
from bandprec.model.robot import Robot
from bandprec.residuals import stencil
from bandprec.residuals.base import Residual, ResidualContext, RowScaled
from bandprec.residuals.constraints import Bound, PositionBound, TorqueBound, VelocityBound, default_bounds
from bandprec.residuals.dynamics_terms import TerminalBraking, TorqueEffort, TorqueLimit, VelocityLimit, default_residuals
from bandprec.residuals.frame_terms import FrameAxis, FramePosition, FrameVelocity
from bandprec.solver import Solution, solve
from bandprec.tasks import metrics, schedule
from bandprec.tasks.registry import available_tasks, load_task, register_task
from bandprec.tasks.schedule import Schedule
from bandprec.tasks.task import Task, Trajectory

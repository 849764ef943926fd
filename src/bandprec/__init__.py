"""bandprec: learn robot trajectories directly from the model-based trajectory loss.

The robot dynamics block (:class:`DynamicsLayer`) returns the dynamic losses and a copy
of the trajectory; its backward multiplies the whole gradient by the inverse of the
banded Gauss–Newton matrix of the dynamic loss (Hasselbring, Frese, Röfer, Sec. 4).
"""

from . import band, dynamics, metrics, robots, stencil, tasks, workers
from .band import NotPositiveDefiniteError
from .kinematics import Kinematics
from .layer import DynamicsLayer, StartGradient
from .residuals import Residual, ResidualContext, RowScaled, TorqueEffort, TorqueLimit, VelocityLimit, default_residuals
from .robot import Robot
from .tasks import Task, Trajectory, available_tasks, load_task, register_task

__version__ = "0.1.0"

__all__ = [
    "DynamicsLayer",
    "Kinematics",
    "NotPositiveDefiniteError",
    "Residual",
    "ResidualContext",
    "Robot",
    "RowScaled",
    "StartGradient",
    "Task",
    "TorqueEffort",
    "TorqueLimit",
    "Trajectory",
    "VelocityLimit",
    "available_tasks",
    "band",
    "default_residuals",
    "dynamics",
    "load_task",
    "metrics",
    "register_task",
    "robots",
    "stencil",
    "tasks",
    "workers",
]

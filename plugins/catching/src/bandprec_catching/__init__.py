"""bandprec-catching: the paper's ball-catching case study (Hasselbring, Frese, Röfer, Sec. 5)."""

from .ball import base_time, flight, sample_throws
from .geometry import CatchGeometry
from .networks import CatchingModel, CatchTimeNet, TrajectoryNet
from .planner import Catcher, Plan
from .refinement import kinematic_correction, network_refinement, refine
from .scene import BALL_FRAME, SceneConfig, robot, scene
from .simulation import ContactConfig, SimulationResult, simulate
from .task import START, Catching

__all__ = [
    "BALL_FRAME",
    "START",
    "CatchGeometry",
    "CatchTimeNet",
    "Catcher",
    "Catching",
    "CatchingModel",
    "ContactConfig",
    "Plan",
    "SceneConfig",
    "SimulationResult",
    "TrajectoryNet",
    "base_time",
    "flight",
    "kinematic_correction",
    "network_refinement",
    "refine",
    "robot",
    "sample_throws",
    "scene",
    "simulate",
]

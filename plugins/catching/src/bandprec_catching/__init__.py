"""bandprec-catching: the paper's ball-catching case study (Hasselbring, Frese, Röfer, Sec. 5).

Laid out by concept: the task and its loss at the top (task, loss, ball, scene, collisions, evaluation),
:mod:`~bandprec_catching.plan` (the networks, their NumPy inference, the refinements, the planner),
:mod:`~bandprec_catching.physics` (contact models, the bat driver, MuJoCo and Drake, the envelope) and
:mod:`~bandprec_catching.pictures` (replays and figures).
"""

from bandprec._compat import install_aliases as _install_aliases
from bandprec_catching.ball import base_time, flight, sample_throws
from bandprec_catching.geometry import CatchGeometry
from bandprec_catching.physics.simulation import ContactConfig, SimulationResult, simulate
from bandprec_catching.plan.networks import CatchingModel, CatchTimeNet, TrajectoryNet
from bandprec_catching.plan.planner import Catcher, Plan
from bandprec_catching.plan.refinement import kinematic_correction, network_refinement, refine
from bandprec_catching.scene import BALL_FRAME, SceneConfig, robot, scene
from bandprec_catching.task import START, Catching

#: the module names of the 0.1 layout (one release, with a DeprecationWarning)
OLD_NAMES = {
    f"bandprec_catching.{old}": f"bandprec_catching.{new}"
    for old, new in {
        "networks": "plan.networks", "inference": "plan.inference", "refinement": "plan.refinement",
        "planner": "plan.planner", "contact": "physics.contact", "driver": "physics.driver",
        "simulation": "physics.simulation", "hydroelastic": "physics.hydroelastic", "envelope": "physics.envelope",
        "replay": "pictures.replay",
    }.items()
}
_install_aliases(OLD_NAMES)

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

"""Via point: a robot starts at rest, passes its tool through a via point p1 at a time t1 and stops at rest at a
goal p2 at the end.

The task input is [p1, p2]; the network maps it to the whole trajectory, added to the robot's start pose. The
task loss is the squared distance of the tool frame to p1 at t1 (q(t1) between the knots, eq. 4) and to p2 at the
last knot; the layer's H holds both terms' curvature (``task_curvature``) and a braking term slows the robot
before the end. :meth:`ViaPoint.instance_problem` gives the same loss for per-instance optima
(:func:`bandprec.solve`). docs/via_point.md.
"""

from __future__ import annotations

from bandprec_via_point.arms import ARMS, Arm
from bandprec_via_point.problem import InstanceProblem, at_time, position_limit_ratios
from bandprec_via_point.task import ACTIVATIONS, MAX_HIDDEN, MAX_KNOTS, ViaPoint, ViaPointNet

__all__ = [
    "ACTIVATIONS", "ARMS", "MAX_HIDDEN", "MAX_KNOTS", "Arm", "InstanceProblem", "ViaPoint", "ViaPointNet", "at_time",
    "position_limit_ratios",
]

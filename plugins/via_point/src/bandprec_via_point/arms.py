"""The robots the via-point task can use: constructor, tool frame, start pose, via box and goal box.

Every box lies within reach of its robot, and a per-instance optimum exists comfortably for every pair of
points in them (widened by the task's default ``sample_margin``) within the default 1.2 s: docs/via_point.md,
"The boxes", says how they were checked.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import bandprec

__all__ = ["ARMS", "Arm", "Box"]

#: x, y, z ranges (m) in the robot's base frame.
Box = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class Arm:
    """A robot for the task: its constructor, tool frame, start pose (rad, at rest), via box and goal box."""

    robot: Callable[[], bandprec.Robot]
    frame: str
    start: tuple[float, ...]
    via_box: Box
    goal_box: Box


ARMS: dict[str, Arm] = {
    # the tool pointing down in front of the robot (reaching's start), at (0.865, 0.164, 0.383)
    "ur10": Arm(
        bandprec.model.robots.ur10, "tool0", (0.0, -1.2, 1.6, -1.97, -1.57, 0.0),
        ((0.7, 0.85), (-0.1, 0.05), (0.45, 0.6)), ((0.65, 0.8), (0.2, 0.35), (0.3, 0.45)),
    ),
    # the "ready" pose, the hand at (0.307, 0, 0.487)
    "panda": Arm(
        bandprec.model.robots.panda, "panda_hand_tcp", (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785),
        ((0.3, 0.4), (-0.15, -0.05), (0.45, 0.55)), ((0.35, 0.45), (0.05, 0.15), (0.35, 0.45)),
    ),
    # the Jaco2 is slow (q̇* 36–48 °/s): small boxes near its start's tool position (-0.227, -0.165, 0.558);
    # provisional: its hardest corner pairs still fall slowly after 300 solver iterations (docs/via_point.md)
    "kinova": Arm(
        bandprec.model.robots.kinova, "j2s6s200_end_effector", (0.0, 2.9, 1.3, -2.0, 1.4, 0.0),
        ((-0.27, -0.23), (-0.21, -0.17), (0.53, 0.57)), ((-0.23, -0.19), (-0.17, -0.13), (0.5, 0.54)),
    ),
}

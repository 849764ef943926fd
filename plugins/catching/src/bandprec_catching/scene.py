"""The catching scene: a UR10 on a mount, a torus bat on its flange, the ball resting in it (Sec. 5.1).

Choices the paper leaves open (docs/design.md), all in :class:`SceneConfig`:

* the UR10 base stands at ``base_position`` in the world (no rotation): (0.2, 0.3, -0.03) m
  puts the sampling box [0.8, 1.2] × [0, 0.6] × [-0.1, 0.2] m 0.6–1.0 m in front of the
  base, well within the 1.3 m reach, and the shoulder joint at z ≈ 0.1 m, so that z = 0
  is "a bit below shoulder level";
* the torus bat (r_major 47 mm, r_minor 12.5 mm) is centred on the flange axis,
  ``bat_offset`` = 30 mm out from the flange (``tool0``), its plane orthogonal to the
  flange's z axis;
* the ball has radius 40 mm (eq. 19 needs r_minor + r_ball > r_major; θ_max = 63.5°) and
  mass 57 g (it cancels in eq. 23 and matters only in a physics check).

The frame ``ball_center`` (on the wrist-3 joint) has its origin at f(q), the centre of a
ball resting in the torus, h = √((r_minor + r_ball)² − r_major²) above the torus plane,
and its z axis is R_z(q), the torus axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

import bandprec
from bandprec.model.robots import UR10_ARMATURE, UR10_MAX_TORQUE, UR10_MAX_VELOCITY, ur10_urdf

__all__ = ["BALL_FRAME", "SceneConfig", "robot", "scene"]

BALL_FRAME = "ball_center"
BAT_FRAME = "bat"


@dataclass(frozen=True)
class SceneConfig:
    """Geometry of the scene (SI units)."""

    base_position: tuple[float, float, float] = (0.2, 0.3, -0.03)
    bat_offset: float = 0.03
    r_major: float = 0.047
    r_minor: float = 0.0125
    r_ball: float = 0.04
    ball_mass: float = 0.057

    def __post_init__(self) -> None:
        numbers = {"bat_offset": self.bat_offset, "r_major": self.r_major, "r_minor": self.r_minor,
                   "r_ball": self.r_ball, "ball_mass": self.ball_mass}
        if len(self.base_position) != 3:
            raise ValueError(f"base_position must hold 3 numbers, got {self.base_position!r}")
        numbers.update({f"base_position[{i}]": v for i, v in enumerate(self.base_position)})
        for name, value in numbers.items():  # NaN passes every comparison below
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"scene setting {name} must be a finite number, got {value!r}")
        if not self.r_minor + self.r_ball > self.r_major:
            raise ValueError(
                f"the ball falls through the bat: r_minor + r_ball = {self.r_minor + self.r_ball} m "
                f"must exceed r_major = {self.r_major} m (eq. 19)"
            )
        if min(self.r_major, self.r_minor, self.r_ball, self.ball_mass) <= 0:
            raise ValueError("radii and ball mass must be positive")

    @property
    def ball_height(self) -> float:
        """Height of the resting ball's centre above the torus plane."""
        return math.sqrt((self.r_minor + self.r_ball) ** 2 - self.r_major**2)

    @property
    def cos_theta_max(self) -> float:
        """cos θ_max of eq. 19: the widest angle between R_z and the reaction force."""
        return self.ball_height / (self.r_minor + self.r_ball)


def scene(config: SceneConfig = SceneConfig()) -> pin.Model:
    """The mounted UR10 with the frames ``bat`` and ``ball_center``; motor inertia in ``model.armature``."""
    model = pin.buildModelFromUrdf(str(ur10_urdf()))
    mount = pin.SE3(np.eye(3), np.asarray(config.base_position, dtype=float))
    for j in range(1, model.njoints):
        if model.parents[j] == 0:
            model.jointPlacements[j] = mount * model.jointPlacements[j]
    for frame in model.frames:
        if frame.parentJoint == 0 and frame.name != "universe":
            frame.placement = mount * frame.placement
    model.armature = UR10_ARMATURE.copy()
    tool = model.frames[model.getFrameId("tool0")]
    bat = tool.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, config.bat_offset]))
    ball = bat * pin.SE3(np.eye(3), np.array([0.0, 0.0, config.ball_height]))
    for name, placement in ((BAT_FRAME, bat), (BALL_FRAME, ball)):
        model.addFrame(pin.Frame(name, tool.parentJoint, tool.parentFrame, placement, pin.FrameType.OP_FRAME))
    model.name = "ur10_catching"
    return model


def robot(config: SceneConfig = SceneConfig()) -> bandprec.Robot:
    """The scene as a :class:`bandprec.Robot` with the paper's limits (Sec. 5.1)."""
    return bandprec.Robot(
        scene(config), max_torque=UR10_MAX_TORQUE, max_velocity=UR10_MAX_VELOCITY, armature=UR10_ARMATURE
    )

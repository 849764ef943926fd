"""The robot model: limits and armature (:class:`Robot`), bundled robots, inverse dynamics and kinematics."""

from __future__ import annotations

from bandprec.model.kinematics import Kinematics
from bandprec.model.robot import Robot

__all__ = ["Kinematics", "Robot"]

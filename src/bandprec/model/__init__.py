"""The robot model: limits and armature (:class:`Robot`), bundled robots, inverse dynamics and kinematics.

This package imports ``robots`` with it (``bandprec.model.robots.ur10()`` after ``import bandprec.model``), not
``dynamics``: the compiled kernels it calls import :mod:`bandprec.model.robot` while this package loads.
"""

from __future__ import annotations

from bandprec.model import robots
from bandprec.model.kinematics import Kinematics
from bandprec.model.robot import Robot

__all__ = ["Kinematics", "Robot", "robots"]

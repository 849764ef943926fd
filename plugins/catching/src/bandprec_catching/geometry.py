"""What the refinements and the evaluation need of a catching task: its robot, kinematics, ball frame and knots.

:class:`CatchGeometry` is the small, frozen view that :meth:`bandprec_catching.Catching.geometry`
returns, so that :mod:`~bandprec_catching.plan.refinement` and :mod:`~bandprec_catching.evaluation`
need not know the task (the modules import one way: geometry → refinement → evaluation → task).
Its fields carry the task's names, and the objects are the task's own (not copies).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import bandprec
from bandprec import Kinematics
from bandprec_catching.scene import SceneConfig

__all__ = ["CatchGeometry", "HasGeometry", "geometry_of"]


@dataclass(frozen=True)
class CatchGeometry:
    """The scene and time grid of a catching task (SI units)."""

    robot: bandprec.Robot  #: the mounted UR10 (its Pinocchio ``model`` and ``data``)
    kinematics: Kinematics  #: differentiable forward kinematics of ``robot``
    frame: int  #: the id of the frame ``ball_center``: f(q) and R_z(q)
    dt: float  #: the knot spacing Δt (s)
    knots: int  #: the knots of a trajectory
    scene: SceneConfig  #: the mount, bat and ball


class HasGeometry(Protocol):
    """Anything with a :class:`CatchGeometry` (a :class:`~bandprec_catching.Catching` task)."""

    @property
    def geometry(self) -> CatchGeometry: ...


def geometry_of(source: CatchGeometry | HasGeometry) -> CatchGeometry:
    """``source`` itself if it is a :class:`CatchGeometry`, else its ``geometry`` (a task's)."""
    return source if isinstance(source, CatchGeometry) else source.geometry

"""Residual terms and their Jacobian blocks over a knot window (eqs. 4-13).

:mod:`~bandprec.residuals.base` holds the protocol and the per-batch context, :mod:`~bandprec.residuals.stencil`
the finite differences of eqs. 5-6, :mod:`~bandprec.residuals.dynamics_terms` the dynamic loss's terms (eqs. 7-10),
:mod:`~bandprec.residuals.frame_terms` task terms on a frame at a time (position, axis, velocity),
:mod:`~bandprec.residuals.constraints` the robot's limits as constraints for an augmented Lagrangian.
"""

from __future__ import annotations

from bandprec.residuals import stencil
from bandprec.residuals.base import Residual, ResidualContext, RowScaled, clip, clip_derivative
from bandprec.residuals.constraints import Bound, PositionBound, TorqueBound, VelocityBound, default_bounds
from bandprec.residuals.dynamics_terms import TerminalBraking, TorqueEffort, TorqueLimit, VelocityLimit, default_residuals
from bandprec.residuals.frame_terms import FrameAxis, FramePosition, FrameVelocity, time_knots

__all__ = [
    "Bound",
    "PositionBound",
    "TorqueBound",
    "VelocityBound",
    "default_bounds",
    "FrameAxis",
    "FramePosition",
    "FrameVelocity",
    "Residual",
    "ResidualContext",
    "RowScaled",
    "TerminalBraking",
    "TorqueEffort",
    "TorqueLimit",
    "VelocityLimit",
    "clip",
    "clip_derivative",
    "default_residuals",
    "stencil",
    "time_knots",
]

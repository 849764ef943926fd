"""Evaluation helpers that tasks share: how close trajectories come to the robot's limits."""

from __future__ import annotations

import numpy as np
import torch

from bandprec.model.robot import Robot
from bandprec.residuals.base import ResidualContext
from bandprec.residuals.constraints import TorqueBound, VelocityBound

__all__ = ["limit_ratios", "trajectory_context"]


def trajectory_context(robot: Robot, dt: float, q: torch.Tensor, q_start: torch.Tensor) -> ResidualContext:
    """The residual context of trajectories given as tensors: ``q`` ``[B, T, D]``, ``q_start`` ``[B, 2, D]`` or
    ``[B, D]`` (at rest), detached and taken to float64 NumPy."""
    qn = q.detach().to("cpu", torch.float64).numpy()
    s = q_start.detach().to("cpu", torch.float64)
    if s.ndim == 2:
        s = s[:, None].expand(-1, 2, -1)
    return ResidualContext(robot, dt, np.ascontiguousarray(qn), np.ascontiguousarray(s.numpy()))


def limit_ratios(robot: Robot, dt: float, q: torch.Tensor, q_start: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """max_t,j |τ_j|/τ*_j and max_t,j |v_j|/q̇*_j per trajectory (> 1: a limit is exceeded).

    ``q`` ``[B, T, D]``, ``q_start`` ``[B, 2, D]`` or ``[B, D]``; τ and v as in eqs. 5–7 (the ratios of
    :class:`~bandprec.residuals.constraints.TorqueBound` and :class:`~bandprec.residuals.constraints.VelocityBound`).
    """
    ctx = trajectory_context(robot, dt, q, q_start)
    return TorqueBound().ratio(ctx).max(axis=(1, 2)), VelocityBound().ratio(ctx).max(axis=(1, 2))

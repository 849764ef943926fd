"""Evaluation helpers that tasks share: how close trajectories come to the robot's limits."""

from __future__ import annotations

import numpy as np
import torch

from bandprec.model.robot import Robot
from bandprec.residuals.base import ResidualContext

__all__ = ["limit_ratios"]


def limit_ratios(robot: Robot, dt: float, q: torch.Tensor, q_start: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """max_t,j |τ_j|/τ*_j and max_t,j |v_j|/q̇*_j per trajectory (> 1: a limit is exceeded).

    ``q`` ``[B, T, D]``, ``q_start`` ``[B, 2, D]`` or ``[B, D]``; τ and v as in eqs. 5–7.
    """
    qn = q.detach().to("cpu", torch.float64).numpy()
    s = q_start.detach().to("cpu", torch.float64)
    if s.ndim == 2:
        s = s[:, None].expand(-1, 2, -1)
    ctx = ResidualContext(robot, dt, qn, np.ascontiguousarray(s.numpy()))
    torque = np.abs(ctx.torque()) / robot.max_torque
    velocity = np.abs(ctx.velocity()) / robot.max_velocity
    return torque.max(axis=(1, 2)), velocity.max(axis=(1, 2))

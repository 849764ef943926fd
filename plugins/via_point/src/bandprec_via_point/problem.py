"""What the task needs besides the network: q(t) between the knots (eq. 4), joint-position limit ratios, and the
per-instance problem of :func:`bandprec.solve` (the same loss, one trajectory per task input)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

import bandprec

__all__ = ["InstanceProblem", "at_time", "position_limit_ratios"]


def at_time(q: torch.Tensor, q0: torch.Tensor, knot: int, frac: float) -> torch.Tensor:
    """q(t) ``[B, D]`` linear between the knots around t (eq. 4): ``knot`` k = ⌊t/Δt⌋ in 0..T and ``frac`` the way
    to k + 1 (:func:`bandprec.residuals.frame_terms.time_knots`); ``q`` ``[B, T, D]`` holds q_1..q_T, ``q0``
    ``[B, D]`` the start, and q_{T+1} = q_T (the robot rests at the end)."""
    full = torch.cat([q0[:, None], q, q[:, -1:]], dim=1)  # knots 0..T+1
    lo, hi = full[:, knot], full[:, knot + 1]
    return lo + frac * (hi - lo)


def position_limit_ratios(robot: bandprec.Robot, q: torch.Tensor | np.ndarray) -> np.ndarray:
    """max_t,j |q_j − c_j| / h_j per trajectory ``[B]`` over the joints with finite position limits (c the middle
    and h the half-width of [lowerPositionLimit, upperPositionLimit]): > 1 where a plan leaves its limits, 0 for a
    robot without finite limits. ``q`` ``[B, T, D]``."""
    qn = q.detach().to("cpu", torch.float64).numpy() if isinstance(q, torch.Tensor) else np.asarray(q, np.float64)
    low, high = robot.position_limits  # ±∞ where a joint has none
    finite = np.isfinite(low) & np.isfinite(high)
    if not finite.any():
        return np.zeros(len(qn))
    centre, half = (low[finite] + high[finite]) / 2, (high[finite] - low[finite]) / 2
    return (np.abs(qn[..., finite] - centre) / half).max(axis=(1, 2))


@dataclass
class InstanceProblem:
    """The task's loss for single trajectories, as :func:`bandprec.solve` takes it: the dynamics terms (the
    paper's penalties, or the effort with ``constraints``), the braking term and the via and goal terms in
    residual form (``FramePosition`` with ``gradient=True``, scale √2: w·½‖r‖² = w·‖Δp‖², the training loss),
    their weights and data, the start and an initial guess. :meth:`solve` runs it;
    ``bandprec.solve(p.robot, p.q, p.q_start, **p.kwargs())`` is the same.
    """

    robot: bandprec.Robot
    dt: float
    q: np.ndarray  #: [B, T, D] the initial guess (default: resting at the start)
    q_start: np.ndarray  #: [B, D] the start, at rest
    residuals: Sequence[bandprec.Residual]
    weights: Mapping[str, float]
    data: Mapping[str, np.ndarray]  #: the targets "via", "goal" [B, 3] and the times "t_via", "t_goal" [B] (s)
    constraints: Sequence[bandprec.Bound] = ()  #: the limits as constraints (none: the penalties in residuals)

    def kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :func:`bandprec.solve` after robot, q and q_start."""
        return {"dt": self.dt, "residuals": list(self.residuals), "constraints": list(self.constraints),
                "weights": {k: v for k, v in self.weights.items() if k in {t.name for t in self.residuals}},
                "data": dict(self.data)}

    def solve(self, **options: Any) -> bandprec.Solution:
        """:func:`bandprec.solve` on this problem; ``options``: its ``max_iterations``, ``tolerance``, ``radius``…"""
        return bandprec.solve(self.robot, self.q, self.q_start, **self.kwargs(), **options)

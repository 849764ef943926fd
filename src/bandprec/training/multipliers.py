"""The multipliers of limits as constraints in training, shared by the samples (the augmented Lagrangian of
:mod:`bandprec.residuals.constraints` over a network's plans).

Per-instance solves keep multipliers per trajectory; a network's trajectories change with every batch, so a run
keeps one multiplier per bound family, knot and joint, λ ``[T+1, D]``, as the shift σ = λ/μ. Each step the layer
adds the bounds' terms μ·½‖max(0, g + σ)‖² per sample (``data[shift_key(name)]``, σ broadcast over the batch),
and after the optimizer step the multipliers take a dual-ascent step on the batch's worst excess,

    σ ← max(0, σ + rate · max_b g_b)        (rate 1: the first-order multiplier step λ ← max(0, λ + μg) of the
                                              batch's worst sample),

so that a limit that some plan of the batch breaks keeps pulling until none does. The state is explicit (the
trainer holds it and checkpoints :meth:`SharedMultipliers.state_dict`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from bandprec.model.robot import Robot
from bandprec.residuals.constraints import Bound, shift_key
from bandprec.tasks.metrics import trajectory_context

__all__ = ["SharedMultipliers"]


class SharedMultipliers:
    """The shared shifts σ = λ/μ of a run's bounds (module docstring); empty until the first batch sets the size."""

    def __init__(self, bounds: Sequence[Bound], penalty: float, rate: float = 1.0) -> None:
        self.bounds = list(bounds)
        self.penalty = float(penalty)
        self.rate = float(rate)
        self.shifts: dict[str, np.ndarray] = {}

    def weights(self) -> dict[str, float]:
        """The weight μ of every bound's term."""
        return {b.name: self.penalty for b in self.bounds}

    def data(self, batch: int, knots: int, dof: int) -> dict[str, torch.Tensor]:
        """The layer's data: each bound's σ ``[B, T+1, D]`` (zeros on the first step)."""
        for b in self.bounds:
            self.shifts.setdefault(b.name, np.zeros((knots + 1, dof)))
            if self.shifts[b.name].shape != (knots + 1, dof):
                raise ValueError(
                    f"the multipliers of {b.name!r} are for {self.shifts[b.name].shape[0] - 1} knots, the trajectories "
                    f"have {knots}"
                )
        return {shift_key(n): torch.from_numpy(s).expand(batch, -1, -1) for n, s in self.shifts.items()}

    def update(self, robot: Robot, dt: float, q: torch.Tensor, q_start: torch.Tensor) -> dict[str, float]:
        """The dual-ascent step on the batch's trajectories ``q`` ``[B, T, D]`` (the ones of the step just taken);
        returns log values: per family the worst excess of the batch and the largest multiplier λ."""
        ctx = trajectory_context(robot, dt, q, q_start)
        row = {}
        for b in self.bounds:
            g = b.constraint(ctx)
            worst = np.where(np.isfinite(g), g, -np.inf).max(axis=0)  # [T+1, D]
            sigma = self.shifts[b.name]
            self.shifts[b.name] = np.where(np.isfinite(worst), np.maximum(sigma + self.rate * worst, 0.0), 0.0)
            finite = g[np.isfinite(g)]
            row[f"excess_{b.quantity}"] = float(max(finite.max(initial=-1.0), 0.0))
            row[f"lambda_{b.quantity}"] = float(self.penalty * self.shifts[b.name].max())
        return row

    def state_dict(self) -> dict[str, Any]:
        shifts = {k: torch.from_numpy(v.copy()) for k, v in self.shifts.items()}
        return {"penalty": self.penalty, "rate": self.rate, "shifts": shifts}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        def array(v: Any) -> np.ndarray:
            return (v.detach().to(torch.float64).numpy() if isinstance(v, torch.Tensor) else np.asarray(v, np.float64)).copy()

        self.shifts = {str(k): array(v) for k, v in dict(state.get("shifts", {})).items()}

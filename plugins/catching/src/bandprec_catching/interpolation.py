"""q(t) between the knots: the piecewise-linear joint path of a velocity-commanded execution (eqs. 4–5).

Knot 0 is ``q_start``, knots 1..T are ``q``; before t = 0 the arm rests at knot 0, after T·Δt at q_T.
:func:`at_time` is the differentiable form (the loss, the network refinement); :func:`joint_path`
the same arithmetic in NumPy (the kinematic refinement, the contact simulation, the pictures),
where a dozen small torch calls would cost more than the work.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["at_time", "joint_path"]


def at_time(q: torch.Tensor, q_start: torch.Tensor, t: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """q(t) (eq. 4, linear between knots) and q̇(t) (eq. 5, the difference quotient around t).

    ``q`` ``[B, T, D]`` (knots 1..T), ``q_start`` ``[B, D]`` (knot 0), ``t`` ``[B]`` seconds;
    differentiable in q and t. Beyond knot T the trajectory rests at q_T.
    """
    knots = torch.cat([q_start[:, None], q, q[:, -1:]], dim=1)  # knots 0..T+1
    s = (t / dt).clamp(0.0, q.shape[1])
    k = torch.floor(s).long().clamp(max=q.shape[1])
    frac = (s - k.to(s.dtype))[:, None]
    idx = k[:, None, None].expand(-1, 1, q.shape[2])
    lo = knots.gather(1, idx)[:, 0]
    hi = knots.gather(1, idx + 1)[:, 0]
    return lo + frac * (hi - lo), (hi - lo) / dt


def joint_path(q: np.ndarray, q_start: np.ndarray, dt: float, times: np.ndarray) -> np.ndarray:
    """q(t) of eq. 4 in NumPy, the arithmetic of :func:`at_time`: one trajectory ``q`` ``[T, D]`` (knots
    1..T), ``q_start`` ``[D]`` (knot 0) at ``times`` ``[S]`` seconds → ``[S, D]``; or B of them, ``[B, T, D]``,
    ``[B, D]``, ``[B, S]`` → ``[B, S, D]``."""
    q = np.asarray(q)
    knots = np.concatenate([np.asarray(q_start)[..., None, :], q, q[..., -1:, :]], axis=-2)  # knots 0..T+1
    s = np.clip(np.asarray(times) / dt, 0.0, q.shape[-2])
    k = np.floor(s).astype(np.int64)  # ≤ T
    if knots.ndim == 2:
        lo, hi = knots[k], knots[k + 1]
    else:
        rows = np.arange(len(knots))[:, None]
        lo, hi = knots[rows, k], knots[rows, k + 1]
    return lo + (s - k)[..., None] * (hi - lo)

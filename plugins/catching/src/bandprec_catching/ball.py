"""The flying ball: drag-free projectile flight, the base catch time (eq. 25), the task inputs (Sec. 5.4)."""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "GRAVITY",
    "TARGET_POSITION_BOX",
    "TARGET_VELOCITY_BOX",
    "TRACE_BACK",
    "base_time",
    "carried_push",
    "flight",
    "sample_throws",
]

#: g in the world frame (m/s²).
GRAVITY = (0.0, 0.0, -9.81)
#: Where the sampled ball states lie 1 s after the start (Sec. 5.4), m and m/s.
TARGET_POSITION_BOX = ((0.8, 1.2), (0.0, 0.6), (-0.1, 0.2))
TARGET_VELOCITY_BOX = ((-3.7, -2.7), (-0.5, 0.5), (-4.1, -3.9))
#: The sampled target states are traced back by this time to the initial state (s).
TRACE_BACK = 1.0


def _g(like: torch.Tensor) -> torch.Tensor:
    return torch.tensor(GRAVITY, dtype=like.dtype, device=like.device)


def flight(p0: torch.Tensor, v0: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ball position and velocity at time t (``[...]``) from (p0, v0) (``[..., 3]``) at t = 0."""
    g = _g(p0)
    t = t[..., None]
    return p0 + v0 * t + 0.5 * g * t**2, v0 + g * t


def base_time(p0: torch.Tensor, v0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """t_base, when the ball crosses z = 0 going down (eq. 25), and whether it does at t ≥ 0.

    Returns ``(t_base [...], ok [...])``; where ``ok`` is false, t_base is 0 (never NaN).
    """
    gz = GRAVITY[2]
    disc = v0[..., 2] ** 2 - 2.0 * p0[..., 2] * gz
    ok = disc >= 0
    t = -(v0[..., 2] + torch.sqrt(torch.clamp(disc, min=0.0))) / gz
    ok = ok & (t >= 0) & torch.isfinite(t)
    return torch.where(ok, t, torch.zeros_like(t)), ok


def sample_throws(batch: int, generator: torch.Generator, margin: float = 0.0) -> torch.Tensor:
    """Initial ball states ``[B, 6]`` (p0, v0): a target state uniform in the boxes, traced back 1 s.

    ``margin`` widens each box by that fraction of its size on every side.
    """
    if not 0.0 <= margin <= 0.5:
        raise ValueError(f"margin must be a fraction of the box size in [0, 0.5], got {margin!r}")
    lo = torch.tensor([b[0] for b in TARGET_POSITION_BOX + TARGET_VELOCITY_BOX], dtype=torch.float64)
    hi = torch.tensor([b[1] for b in TARGET_POSITION_BOX + TARGET_VELOCITY_BOX], dtype=torch.float64)
    lo, hi = lo - margin * (hi - lo), hi + margin * (hi - lo)
    target = lo + torch.rand(batch, 6, generator=generator, dtype=torch.float64) * (hi - lo)
    back = torch.full((batch,), -TRACE_BACK, dtype=torch.float64)
    p0, v0 = flight(target[:, :3], target[:, 3:], back)
    return torch.cat([p0, v0], dim=1)


def carried_push(seats: np.ndarray, dt: float) -> np.ndarray:
    """F/m per knot 0..T of a ball carried at the seats f(q) ``[T+1, 3]`` (NumPy): the bat's push f̈ − g, with
    f(q_{T+1}) = f(q_T) (eqs. 20–21)."""
    p = np.concatenate([seats[:1], seats, seats[-1:]])
    return (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2 - np.asarray(GRAVITY)

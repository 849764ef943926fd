"""The catching task loss (Sec. 5.2, eqs. 16–24) on the dynamics layer's ``q_out``."""

from __future__ import annotations

import torch

from bandprec import Kinematics

from .ball import GRAVITY
from .interpolation import at_time

__all__ = ["at_time", "balance", "catch_terms", "mount_clearance", "shoulder_lift"]


def catch_terms(
    kin: Kinematics, frame: int, q: torch.Tensor, q_start: torch.Tensor, extras: dict[str, torch.Tensor], dt: float,
    velocity_factor: float,
) -> dict[str, torch.Tensor]:
    """Position (eq. 16), velocity (eq. 17) and rotation (eq. 18) terms, each ``[B]``."""
    qc, qdc = at_time(q, q_start, extras["t_catch"], dt)
    position, rotation = kin.placement(qc, frame)
    velocity, _ = kin.velocity(qc, qdc, frame)
    p_catch, v_catch = extras["p_catch"], extras["v_catch"]
    return {
        "position": (position - p_catch).square().sum(-1),
        "velocity": (velocity - velocity_factor * v_catch).square().sum(-1),
        "rotation": torch.linalg.cross(rotation[..., 2], -v_catch).square().sum(-1),
    }


def balance(
    kin: Kinematics, frame: int, q: torch.Tensor, q_start: torch.Tensor, t_catch: torch.Tensor, dt: float,
    cos_theta_max: float, fraction: float, exact: bool = False,
) -> torch.Tensor:
    """The balance penalty of eq. 23, ``[B]``, summed over the knots ⌈t_catch⌉..T.

    The reaction force per mass F/m = p̈ − g (eq. 20) comes from the Cartesian second
    difference of f (eq. 21) with the gradient stopped; the gradient flows through R_z
    in cos θ = Fᵀ R_z / ‖F‖ (eq. 22) only, as in the paper. ``exact``: the gradient also
    flows through F (the same value; for per-instance solves of the loss itself).
    """
    knots = torch.cat([q_start[:, None], q], dim=1)  # knots 0..T
    position, rotation = kin.placement(knots, frame)
    with torch.set_grad_enabled(exact and torch.is_grad_enabled()):
        p = torch.cat([position, position[:, -1:]], dim=1)  # f(q_{T+1}) = f(q_T)
        accel = (p[:, 2:] + p[:, :-2] - 2 * p[:, 1:-1]) / dt**2  # knots 1..T
        force = accel - torch.tensor(GRAVITY, dtype=q.dtype)
        norm = force.norm(dim=-1)
        direction = force / norm.clamp(min=1e-9)[..., None]
    cos = (direction * rotation[:, 1:, :, 2]).sum(-1)
    penalty = torch.relu(norm * (cos_theta_max - fraction * cos)).square()
    knot = torch.arange(1, q.shape[1] + 1, dtype=q.dtype)
    after = knot[None, :] >= torch.ceil(t_catch / dt)[:, None]
    return (penalty * after).sum(-1)


def shoulder_lift(q: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """The footnote's self-collision term: Σ_t of the squared excess of the shoulder-lift angle over [low, high]."""
    angle = q[..., 1]
    return (torch.relu(angle - high) + torch.relu(low - angle)).square().sum(-1)


def mount_clearance(
    kin: Kinematics, frames: list[int], q: torch.Tensor, base: tuple[float, float, float], radius: float, height: float
) -> torch.Tensor:
    """Σ over knots and ``frames`` of the squared depth by which a frame enters the space around the mount,
    ``[B]``: closer than ``radius`` to the vertical axis through the base and lower than ``height`` above it."""
    total = torch.zeros(q.shape[0], dtype=q.dtype)
    bx, by, bz = base
    for frame in frames:
        p = kin.position(q, frame)
        rho = torch.sqrt((p[..., 0] - bx) ** 2 + (p[..., 1] - by) ** 2 + 1e-12)
        inside = torch.relu(radius - rho) * torch.relu(bz + height - p[..., 2])
        total = total + inside.square().sum(-1)
    return total

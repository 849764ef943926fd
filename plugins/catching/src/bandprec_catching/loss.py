"""The catching task loss (Sec. 5.2, eqs. 16–24) on the dynamics layer's ``q_out``."""

from __future__ import annotations

import torch

from bandprec import Kinematics
from bandprec_catching.ball import GRAVITY
from bandprec_catching.interpolation import at_time

__all__ = ["at_time", "balance", "catch_terms", "mount_clearance", "rebound", "rebound_velocity", "shoulder_lift"]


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
    bx, by, bz = base
    p, _ = kin.placements(q, frames)  # [B, T, F, 3]
    rho = torch.sqrt((p[..., 0] - bx) ** 2 + (p[..., 1] - by) ** 2 + 1e-12)
    inside = torch.relu(radius - rho) * torch.relu(bz + height - p[..., 2])
    return inside.square().sum((-1, -2))


def rebound_velocity(v_ball: torch.Tensor, v_bat: torch.Tensor, normal: torch.Tensor, restitution: float) -> torch.Tensor:
    """The ball's world velocity after an impact along ``normal`` (unit, ``[..., 3]``): the normal part of its
    velocity relative to the bat reversed and scaled by ``restitution``, the tangential part kept."""
    normal_speed = ((v_ball - v_bat) * normal).sum(-1, keepdim=True)
    return v_ball - (1.0 + restitution) * torch.clamp(normal_speed, max=0.0) * normal


def rebound(
    kin: Kinematics, frame: int, q: torch.Tensor, q_start: torch.Tensor, extras: dict[str, torch.Tensor], dt: float,
    restitution: float,
) -> dict[str, torch.Tensor]:
    """The post-impact terms, each ``[B]``: the rebound caught again (not in the paper; docs/catching.md).

    The ball bounces off the bat at t_catch (:func:`rebound_velocity` with the bat's planned velocity and
    axis R_z there) and flies drag-free. It lands back at the first time its offset d = p_ball − f(q_t)
    crosses to the closed side of the torus (dᵀR_z = 0, linear between the knots). There
    ``rebound_position`` is its squared distance from the bat's axis (eq. 16 for the second catch) and
    ``rebound_rotation`` ‖R_z × (−ḋ)‖² (eq. 18 with the velocity relative to the bat). A ball that has not
    landed by T counts ‖d_T‖² and ‖R_z × (−ḋ)‖² at T. Differentiable in q and t_catch.
    """
    t_catch, p_catch, v_catch = extras["t_catch"], extras["p_catch"], extras["v_catch"]
    qc, qdc = at_time(q, q_start, t_catch, dt)
    _, rotation = kin.placement(qc, frame)
    v_bat, _ = kin.velocity(qc, qdc, frame)
    v_out = rebound_velocity(v_catch, v_bat, rotation[..., 2], restitution)
    knots = torch.cat([q_start[:, None], q], dim=1)  # knots 0..T
    times = dt * torch.arange(q.shape[1] + 1, dtype=q.dtype)
    tau = (times[None, :] - t_catch[:, None])[..., None]  # [B, T + 1, 1] s after the impact
    ball = p_catch[:, None] + v_out[:, None] * tau + 0.5 * torch.tensor(GRAVITY, dtype=q.dtype) * tau.square()
    seat, axes = kin.placement(knots, frame)
    d, n = ball - seat, axes[..., 2]
    along = (d * n).sum(-1)
    after = tau[..., 0] > 0
    up = torch.cummax((after & (along > 0)).to(q.dtype), dim=1).values.bool()  # has left the bat
    down = after & ~(along > 0) & torch.cat([torch.zeros_like(up[:, :1]), up[:, :-1]], dim=1)
    landed = down.any(1)
    k = torch.where(landed, down.to(torch.int64).argmax(1), torch.full_like(landed, q.shape[1], dtype=torch.int64))
    rows = torch.arange(len(q))
    d1, d0, n1, n0 = d[rows, k], d[rows, k - 1], n[rows, k], n[rows, k - 1]
    a1, a0 = along[rows, k], along[rows, k - 1]
    lam = torch.where(landed, a0 / (a0 - a1).clamp(min=1e-12), torch.ones_like(a0))[:, None]
    d_land = d0 + lam * (d1 - d0)
    n_land = torch.nn.functional.normalize(n0 + lam * (n1 - n0), dim=-1)
    closing = (d1 - d0) / dt  # the ball's velocity relative to the seat there
    off = d_land - torch.where(landed[:, None], (d_land * n_land).sum(-1, keepdim=True) * n_land, torch.zeros_like(d_land))
    return {
        "rebound_position": off.square().sum(-1),
        "rebound_rotation": torch.linalg.cross(n_land, -closing).square().sum(-1),
    }

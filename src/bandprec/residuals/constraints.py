"""Limits as inequality constraints g(q) ≤ 0, for an augmented Lagrangian: torque, velocity and joint position.

The paper's limit terms (eqs. 9, 10) are penalties: a task that pulls harder than the penalty's slope
moves the optimum past the limit. A *bound* instead states the limit as a constraint per knot t and
joint j, normalized by the limit (``fraction`` of it; 1: the limit itself):

    torque    g = |τ_t,j| / τ*_j − 1                  t = 0..T      (τ of eq. 7)
    velocity  g = |v_t,j| / q̇*_j − 1                  t = 0..T − 1  (v of eq. 5; v_T ≡ 0)
    position  g = |q_t,j − c_j| / h_j − 1             t = 1..T      (c, h: the centre and half-width of the
                                                                     joint's range; q_0 is the given start)

An augmented Lagrangian (Powell–Hestenes–Rockafellar; Nocedal & Wright, *Numerical Optimization*,
2nd ed., eq. 17.65) adds, for multipliers λ ≥ 0 and a penalty μ > 0,

    ψ(q) = μ/2 Σ_i max(0, g_i(q) + λ_i/μ)² − Σ_i λ_i² / (2μ).

A bound is a :class:`~bandprec.residuals.base.Residual` whose residual is r_i = max(0, g_i + σ_i), with
the *shift* σ = λ/μ read from ``ctx.data[shift_key(name)]`` (``[B, T+1, D]``, absent: 0, a plain
quadratic penalty of the excess); weighted with μ, its loss μ·½‖r‖² is ψ up to a constant. Its
gradient is max(0, μg + λ)·∂g, and its Gauss–Newton block μ·∂gᵀ∂g on the active rows shares the
Jacobian bases of the dynamics terms (∂τ/∂q, ∂v/∂q), so H keeps its band (eq. 14). The first-order
multiplier update λ ← max(0, λ + μg) is σ ← max(0, g + σ) = r at a fixed μ (:func:`next_shift`).
"""

from __future__ import annotations

import numpy as np

from bandprec.model.robot import Robot
from bandprec.residuals import stencil
from bandprec.residuals.base import ResidualContext, RowScaled

__all__ = ["Bound", "model_key", "PositionBound", "TorqueBound", "VelocityBound", "default_bounds", "next_shift", "shift_key"]


def shift_key(name: str) -> str:
    """The data key of a bound's shift σ = λ/μ (``ResidualContext.data``)."""
    return f"{name}_shift"


def model_key(name: str) -> str:
    """The data key of a predicted active set of a bound (``[B, T+1, D]`` bool, :meth:`Bound.active_rows`)."""
    return f"{name}_model"


def next_shift(g: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """σ ← max(0, g + σ): the multiplier update λ ← max(0, λ + μg) in units of σ = λ/μ (fixed μ)."""
    return np.maximum(g + shift, 0.0)


def _fraction(name: str, value: float) -> float:
    if isinstance(value, (bool, str)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number in (0, 1], got {value!r}")
    if not 0.0 < float(value) <= 1.0:
        raise ValueError(f"{name} must lie in (0, 1], got {value}")
    return float(value)


class Bound:
    """A family of limits g(q) ≤ 0, one per knot and joint, as an augmented-Lagrangian residual (module docstring).

    Subclasses give :meth:`ratio` (g + 1, ``[B, T+1, D]``; rows without a limit −∞) and :meth:`_jacobian`
    (∂g on the rows as if active, a :class:`RowScaled`).
    """

    name: str
    offsets: tuple[int, ...]
    #: What the bound limits, for reports ("torque", "velocity", "position").
    quantity: str

    def __init__(self, fraction: float = 1.0) -> None:
        self.fraction = _fraction(f"{type(self).__name__} fraction", fraction)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(fraction={self.fraction:g})"

    def ratio(self, ctx: ResidualContext) -> np.ndarray:
        """The quantity relative to its (fraction of the) limit, |τ|/τ*, |v|/q̇*, |q − c|/h (> 1 over it), ``[B, T+1, D]``."""
        raise NotImplementedError

    def constraint(self, ctx: ResidualContext) -> np.ndarray:
        """g = ratio − 1 ``[B, T+1, D]``: ≤ 0 where the limit holds, its excess relative to the limit where it does not."""
        return self.ratio(ctx) - 1.0

    def shift(self, ctx: ResidualContext) -> np.ndarray | float:
        """σ = λ/μ from the context's data, or 0 where it holds none."""
        key = shift_key(self.name)
        if key not in ctx.data:
            return 0.0
        value = np.asarray(ctx.data[key], dtype=np.float64)
        want = (ctx.batch, ctx.knots, ctx.robot.dof)
        if value.shape != want:
            raise ValueError(f"data[{key!r}] must have shape {list(want)} for bound {self.name!r}, got {list(value.shape)}")
        return value

    def active_rows(self, ctx: ResidualContext, g: np.ndarray | None = None) -> np.ndarray:
        """The rows of the model ``[B, T+1, D]`` bool: those with g + σ > 0, or the predicted active set given in
        ``ctx.data[model_key(name)]`` (the model of a step that changes the active set, :func:`bandprec.solve`).
        ``g``: :meth:`constraint`, if computed already."""
        g = self.constraint(ctx) if g is None else g
        model = ctx.data.get(model_key(self.name))
        if model is None:
            return np.isfinite(g) & (g + self.shift(ctx) > 0.0)
        return np.isfinite(g) & np.asarray(model, dtype=bool)

    def residual(self, ctx: ResidualContext) -> np.ndarray:
        """max(0, g + σ); with a predicted active set, g + σ on its rows (the quadratic piece beyond the kink)."""
        g = self.constraint(ctx)
        if model_key(self.name) in ctx.data:
            return np.where(self.active_rows(ctx, g), g + self.shift(ctx), 0.0)
        return np.where(np.isfinite(g), np.maximum(g + self.shift(ctx), 0.0), 0.0)

    def jacobian(self, ctx: ResidualContext) -> RowScaled:
        jac = self._jacobian(ctx)
        return RowScaled(np.where(self.active_rows(ctx), jac.scale, 0.0), jac.base)

    def change(self, ctx: ResidualContext, step: np.ndarray) -> np.ndarray:
        """∂g·step ``[B, T+1, D]``: the first-order change of g along a change ``step`` ``[B, T, D]`` of the free
        knots (the start fixed), on every row with a limit (0 elsewhere)."""
        jac = self._jacobian(ctx)
        window = stencil.windows(step, np.zeros_like(ctx.q_start), self.offsets)  # [B, T+1, S, D]
        base = np.broadcast_to(jac.base, (ctx.batch, ctx.knots, *jac.base.shape[2:]))
        out = np.einsum("btmsd,btsd->btm", base, window) * jac.scale
        return np.where(np.isfinite(self.constraint(ctx)), out, 0.0)

    def _jacobian(self, ctx: ResidualContext) -> RowScaled:
        raise NotImplementedError


class TorqueBound(Bound):
    """|τ_t| ≤ fraction·τ* for t = 0..T (τ of eq. 7, armature included)."""

    name = "torque_bound"
    offsets = stencil.DYNAMICS_OFFSETS
    quantity = "torque"

    def ratio(self, ctx: ResidualContext) -> np.ndarray:
        return np.abs(ctx.torque()) / (self.fraction * ctx.robot.max_torque)

    def _jacobian(self, ctx: ResidualContext) -> RowScaled:
        tau = ctx.torque()
        return RowScaled(np.sign(tau) / (self.fraction * ctx.robot.max_torque), ctx.torque_jacobian())


class VelocityBound(Bound):
    """|v_t| ≤ fraction·q̇* for t = 0..T − 1 (eq. 5; v_T ≡ 0 holds it always)."""

    name = "velocity_bound"
    offsets = (0, 1)
    quantity = "velocity"

    def ratio(self, ctx: ResidualContext) -> np.ndarray:
        return np.abs(ctx.velocity()) / (self.fraction * ctx.robot.max_velocity)

    def _jacobian(self, ctx: ResidualContext) -> RowScaled:
        v = ctx.velocity()
        return RowScaled(np.sign(v) / (self.fraction * ctx.robot.max_velocity), ctx.difference_jacobian())


class PositionBound(Bound):
    """lower ≤ q_t ≤ upper for t = 1..T, inside ``fraction`` of each range about its centre, for the joints
    with a finite range (:attr:`bandprec.Robot.position_limits`; continuous joints have none). Row 0 is the
    given start q_0, which the bound leaves alone."""

    name = "position_bound"
    offsets = (0,)
    quantity = "position"

    def _range(self, robot: Robot) -> tuple[np.ndarray, np.ndarray]:
        """The centre c and the half-width h of each joint's range (0 and ∞ for a joint without one)."""
        lower, upper = robot.position_limits
        limited = np.isfinite(lower) & np.isfinite(upper)
        centre = np.where(limited, (np.where(limited, lower, 0.0) + np.where(limited, upper, 0.0)) / 2, 0.0)
        half = np.where(limited, self.fraction * (np.where(limited, upper, 1.0) - np.where(limited, lower, 0.0)) / 2, np.inf)
        return centre, half

    def ratio(self, ctx: ResidualContext) -> np.ndarray:
        centre, half = self._range(ctx.robot)
        limited = np.isfinite(half)
        q = ctx.window(self.offsets)[:, :, 0]
        ratio = np.full(q.shape, -np.inf)
        ratio[..., limited] = np.abs(q[..., limited] - centre[limited]) / half[limited]
        ratio[:, 0] = -np.inf  # q_0: the given start
        return ratio

    def _jacobian(self, ctx: ResidualContext) -> RowScaled:
        centre, half = self._range(ctx.robot)
        q = ctx.window(self.offsets)[:, :, 0]
        scale = np.where(np.isfinite(half), np.sign(q - centre) / half, 0.0)
        base = np.eye(ctx.robot.dof)[None, None, :, None, :]  # ∂q_t/∂q_t
        return RowScaled(scale, base)


def default_bounds(fraction: float = 1.0) -> list[Bound]:
    """The robot's limits as constraints: torque, velocity and joint position, each at ``fraction`` of its limit."""
    return [TorqueBound(fraction), VelocityBound(fraction), PositionBound(fraction)]

"""The dynamic loss's own terms: effort, soft torque and velocity limits, terminal braking (eqs. 7-10).

Each is a :class:`~bandprec.residuals.base.Residual`; :func:`default_residuals` gives the paper's three.
"""

from __future__ import annotations

import numpy as np

from bandprec.residuals import stencil
from bandprec.residuals.base import Residual, ResidualContext, RowScaled, clip, clip_derivative

__all__ = ["PAPER_DYNAMICS_WEIGHTS", "TerminalBraking", "TorqueEffort", "TorqueLimit", "VelocityLimit", "default_residuals"]

#: The paper's weights of the dynamics terms (Sec. 5.4): α_τ = 1, α_τ* = 1, α_q̇* = 5.
PAPER_DYNAMICS_WEIGHTS: dict[str, float] = {"torque": 1.0, "torque_limit": 1.0, "velocity_limit": 5.0}


class TorqueEffort:
    """τ_t/τ*: the squared-torque effort (eq. 7)."""

    name = "torque"
    offsets = stencil.DYNAMICS_OFFSETS

    def residual(self, ctx: ResidualContext) -> np.ndarray:
        return ctx.torque() / ctx.robot.max_torque

    def jacobian(self, ctx: ResidualContext) -> RowScaled:
        scale = np.broadcast_to(1.0 / ctx.robot.max_torque, ctx.torque().shape)
        return RowScaled(scale, ctx.torque_jacobian())


class TorqueLimit:
    """clip(|τ_t|/τ*, c_τ*): the soft torque limit (eq. 9)."""

    name = "torque_limit"
    offsets = stencil.DYNAMICS_OFFSETS

    def __init__(self, fraction: float = 0.9) -> None:
        self.fraction = _fraction("torque_limit_fraction", fraction)

    def residual(self, ctx: ResidualContext) -> np.ndarray:
        return clip(np.abs(ctx.torque()) / ctx.robot.max_torque, self.fraction)

    def jacobian(self, ctx: ResidualContext) -> RowScaled:
        tau = ctx.torque()
        scale = clip_derivative(np.abs(tau) / ctx.robot.max_torque, self.fraction) * np.sign(tau) / ctx.robot.max_torque
        return RowScaled(scale, ctx.torque_jacobian())


class VelocityLimit:
    """clip(|v_t|/q̇*, c_q̇*): the soft velocity limit (eq. 10); v_T ≡ 0 adds nothing."""

    name = "velocity_limit"
    offsets = (0, 1)

    def __init__(self, fraction: float = 0.9) -> None:
        self.fraction = _fraction("velocity_limit_fraction", fraction)

    def residual(self, ctx: ResidualContext) -> np.ndarray:
        return clip(np.abs(ctx.velocity()) / ctx.robot.max_velocity, self.fraction)

    def jacobian(self, ctx: ResidualContext) -> RowScaled:
        v = ctx.velocity()
        vmax = ctx.robot.max_velocity
        scale = clip_derivative(np.abs(v) / vmax, self.fraction) * np.sign(v) / vmax
        return RowScaled(scale, ctx.difference_jacobian())


class TerminalBraking:
    """v_t/q̇* for the last ``knots`` knots (t = T − knots .. T − 1): asks the robot to slow down before the
    end, where q_{T+1} = q_T stops it within one knot (docs/robots.md). Not in the paper."""

    name = "terminal_braking"
    offsets = (0, 1)

    def __init__(self, knots: int = 25) -> None:
        if isinstance(knots, bool) or not isinstance(knots, int) or knots < 1:
            raise ValueError(f"knots must be a positive integer (the last knots to brake over), got {knots!r}")
        self.knots = knots

    def _rows(self, ctx: ResidualContext) -> np.ndarray:
        """[T+1, 1]: 1 on the braking rows (the last ``knots`` velocities; v_T ≡ 0 adds nothing)."""
        rows = np.zeros((ctx.knots, 1))
        rows[max(0, ctx.knots - 1 - self.knots) : ctx.knots - 1] = 1.0
        return rows

    def residual(self, ctx: ResidualContext) -> np.ndarray:
        return self._rows(ctx) * ctx.velocity() / ctx.robot.max_velocity

    def jacobian(self, ctx: ResidualContext) -> RowScaled:
        scale = np.broadcast_to(self._rows(ctx) / ctx.robot.max_velocity, ctx.velocity().shape)
        return RowScaled(scale, ctx.difference_jacobian())


def _fraction(name: str, value: float) -> float:
    """``value`` as a float, if it is a number in [0, 1) (not a string or a bool)."""
    if isinstance(value, (bool, str)) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a number in [0, 1), got {value!r} ({type(value).__name__})")
    value = float(value)
    if not 0.0 <= value < 1.0:
        raise ValueError(f"{name} must lie in [0, 1), got {value}")
    return value


def default_residuals(torque_limit_fraction: float = 0.9, velocity_limit_fraction: float = 0.9) -> list[Residual]:
    """The paper's three terms: effort (eq. 7), torque limit (eq. 9), velocity limit (eq. 10)."""
    return [TorqueEffort(), TorqueLimit(torque_limit_fraction), VelocityLimit(velocity_limit_fraction)]

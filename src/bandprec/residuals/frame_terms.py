"""Residual terms of a frame at a time: task curvature for H, and task losses for :func:`bandprec.solve`.

H (eq. 14) holds the curvature of the dynamic loss only. Where a task loss is a frame's
position, axis or velocity at a time (the catching loss of eqs. 16–18, a reaching target),
these terms put its Gauss–Newton curvature into H as well, so that the preconditioned step
is a Gauss–Newton step of the whole loss. Each term reads its per-sample data from the
layer's ``data`` argument (``ResidualContext.data``): a time t ``[B]`` in seconds and a
target ``[B, 3]``; the frame is taken at q(t), linear between the knots around t (eq. 4).

A term with ``gradient=False`` gives curvature only: its loss output is 0 and its gradient
is left out of the step, so a task loss computed elsewhere (in torch, on ``q_out``) keeps
supplying the gradient, and the term's weight in the total loss (its upstream gradient)
scales its curvature. Give it the weight of the task loss it stands for; ``scale`` √2 turns
the layer's ½‖r‖² into the paper's ‖·‖² (eqs. 16–18).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin

from bandprec.residuals.base import ResidualContext

__all__ = ["FrameAxis", "FramePosition", "FrameVelocity", "time_knots"]


def time_knots(t: np.ndarray, dt: float, knots: int) -> tuple[np.ndarray, np.ndarray]:
    """For times t ``[B]`` (s): the knot k = ⌊t/Δt⌋ in 0..T before t and the fraction of the way to k + 1 (eq. 4).

    Times beyond the last knot T rest there (q(t) = q_T); negative times are the start q_0.
    """
    s = np.clip(np.asarray(t, dtype=np.float64) / dt, 0.0, float(knots))
    k = np.minimum(np.floor(s).astype(np.int64), knots)
    return k, s - k


class _FrameAtTime:
    """Shared machinery: q(t), the frame's placement, Jacobian and velocity there, cached per context."""

    offsets = (0, 1)  # row k holds knots k, k + 1
    size = 3

    def __init__(
        self, frame: str, *, name: str, time: str, target: str, scale: float = 1.0, target_scale: float = 1.0,
        gradient: bool = True,
    ) -> None:
        for label, value in (("frame", frame), ("name", name), ("time", time), ("target", target)):
            if not isinstance(value, str) or not value:
                raise TypeError(f"{label} must be a non-empty string, got {value!r}")
        for label, value in (("scale", scale), ("target_scale", target_scale)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                raise TypeError(f"{label} must be a finite number, got {value!r}")
        self.frame, self.name, self.time, self.target = frame, name, time, target
        self.scale, self.target_scale, self.gradient = float(scale), float(target_scale), bool(gradient)

    def __repr__(self) -> str:
        kind = "" if self.gradient else ", curvature only"
        return f"{type(self).__name__}({self.frame!r} at data[{self.time!r}] against data[{self.target!r}]{kind})"

    def _data(self, ctx: ResidualContext, key: str, shape: tuple[int, ...]) -> np.ndarray:
        if key not in ctx.data:
            raise ValueError(f"term {self.name!r} needs data[{key!r}]: pass it in the layer's data argument")
        value = np.asarray(ctx.data[key], dtype=np.float64)
        if value.shape != (ctx.batch, *shape):
            raise ValueError(
                f"data[{key!r}] must have shape {[ctx.batch, *shape]} for term {self.name!r}, got {list(value.shape)}"
            )
        return value

    def _kinematics(self, ctx: ResidualContext) -> dict[str, Any]:
        """Knot, fraction, q(t), q̇(t) and the frame's placement, Jacobian (LOCAL_WORLD_ALIGNED) and
        velocity derivatives at q(t), for every sample."""
        key = ("frame_at_time", self.frame, self.time)
        if key in ctx._cache:
            return ctx._cache[key]  # type: ignore[return-value]
        model = ctx.robot.model
        if not model.existFrame(self.frame):
            raise ValueError(f"term {self.name!r}: the robot has no frame {self.frame!r}")
        fid = model.getFrameId(self.frame)
        k, frac = time_knots(self._data(ctx, self.time, ()), ctx.dt, ctx.q.shape[1])
        win = ctx.window(self.offsets)  # [B, T+1, 2, D]: knots t, t + 1
        rows = np.arange(ctx.batch)
        lo, hi = win[rows, k, 0], win[rows, k, 1]
        q_t = lo + frac[:, None] * (hi - lo)
        qd_t = (hi - lo) / ctx.dt
        data = model.createData()
        bsz, dof = ctx.batch, ctx.robot.dof
        out = {
            "k": k, "frac": frac, "position": np.empty((bsz, 3)), "rotation": np.empty((bsz, 3, 3)),
            "jacobian": np.empty((bsz, 6, dof)), "velocity": np.empty((bsz, 3)), "dv_dq": np.empty((bsz, 3, dof)),
        }
        zero = np.zeros(dof)
        for b in range(bsz):
            pin.computeForwardKinematicsDerivatives(model, data, q_t[b], qd_t[b], zero)
            pin.updateFramePlacements(model, data)
            out["position"][b] = data.oMf[fid].translation
            out["rotation"][b] = data.oMf[fid].rotation
            out["jacobian"][b] = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            velocity = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear
            out["velocity"][b] = velocity
            # v = R v_local: ∂v/∂q = R ∂v_local/∂q − [v]× J_angular. (Pinocchio's own LOCAL_WORLD_ALIGNED
            # ∂v/∂q is of the spatial velocity, not of this vector; the LOCAL one is, in local axes.)
            dv_dq_local, _ = pin.getFrameVelocityDerivatives(model, data, fid, pin.LOCAL)
            out["dv_dq"][b] = out["rotation"][b] @ np.asarray(dv_dq_local)[:3] - _skew(velocity) @ out["jacobian"][b, 3:]
        ctx._cache[key] = out  # type: ignore[assignment]
        return out

    def _rows(self, ctx: ResidualContext, value: np.ndarray) -> np.ndarray:
        r = np.zeros((ctx.batch, ctx.knots, self.size))
        r[np.arange(ctx.batch), self._kinematics(ctx)["k"]] = self.scale * value
        return r

    def _blocks(self, ctx: ResidualContext, d_lo: np.ndarray, d_hi: np.ndarray) -> np.ndarray:
        """The Jacobian ``[B, T+1, m, 2, D]`` with row k's blocks w.r.t. knots k and k + 1."""
        jac = np.zeros((ctx.batch, ctx.knots, self.size, 2, ctx.robot.dof))
        rows, k = np.arange(ctx.batch), self._kinematics(ctx)["k"]
        jac[rows, k, :, 0] = self.scale * d_lo
        jac[rows, k, :, 1] = self.scale * d_hi
        return jac

    def _interpolated(self, ctx: ResidualContext, d_qt: np.ndarray) -> np.ndarray:
        """The Jacobian of a quantity of q(t) alone (derivative ``d_qt`` ``[B, m, D]`` w.r.t. q(t))."""
        frac = self._kinematics(ctx)["frac"][:, None, None]
        return self._blocks(ctx, (1.0 - frac) * d_qt, frac * d_qt)


class FramePosition(_FrameAtTime):
    """r = scale·(f(q(t)) − target_scale·p): a frame's position at a time (the form of eq. 16)."""

    def residual(self, ctx: ResidualContext) -> np.ndarray:
        kin = self._kinematics(ctx)
        return self._rows(ctx, kin["position"] - self.target_scale * self._data(ctx, self.target, (3,)))

    def jacobian(self, ctx: ResidualContext) -> np.ndarray:
        return self._interpolated(ctx, self._kinematics(ctx)["jacobian"][:, :3])


class FrameAxis(_FrameAtTime):
    """r = scale·(a(q(t)) × target_scale·d): a frame axis ``axis`` (0, 1, 2: x, y, z) parallel to a
    direction d (the form of eq. 18: R_z × −ṗ_catch, with target_scale −1)."""

    def __init__(self, frame: str, *, axis: int = 2, **kwargs: Any) -> None:
        super().__init__(frame, **kwargs)
        if axis not in (0, 1, 2):
            raise ValueError(f"axis must be 0, 1 or 2 (x, y, z), got {axis!r}")
        self.axis = axis

    def residual(self, ctx: ResidualContext) -> np.ndarray:
        kin = self._kinematics(ctx)
        d = self.target_scale * self._data(ctx, self.target, (3,))
        return self._rows(ctx, np.cross(kin["rotation"][:, :, self.axis], d))

    def jacobian(self, ctx: ResidualContext) -> np.ndarray:
        # da = ω × a, so d(a × d) = (ω × a) × d = [d]× [a]× ω with ω = J_angular dq
        kin = self._kinematics(ctx)
        d = self.target_scale * self._data(ctx, self.target, (3,))
        return self._interpolated(ctx, _skew(d) @ _skew(kin["rotation"][:, :, self.axis]) @ kin["jacobian"][:, 3:])


class FrameVelocity(_FrameAtTime):
    """r = scale·(J(q(t)) q̇(t) − target_scale·v): a frame's linear velocity at a time (the form of eq. 17),
    q̇(t) the difference quotient of the knots around t (eq. 5)."""

    def residual(self, ctx: ResidualContext) -> np.ndarray:
        kin = self._kinematics(ctx)
        return self._rows(ctx, kin["velocity"] - self.target_scale * self._data(ctx, self.target, (3,)))

    def jacobian(self, ctx: ResidualContext) -> np.ndarray:
        kin = self._kinematics(ctx)
        frac = kin["frac"][:, None, None]
        dv_dq, j = kin["dv_dq"], kin["jacobian"][:, :3] / ctx.dt
        return self._blocks(ctx, (1.0 - frac) * dv_dq - j, frac * dv_dq + j)


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]× for vectors ``[B, 3]``: ``[B, 3, 3]``."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out

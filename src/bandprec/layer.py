"""The robot-dynamics block: losses forward, the preconditioned gradient backward (Sec. 4.2, 4.3).

``q_out, losses = layer(q, q_start)``. Forward: the unweighted losses of each residual
term (eqs. 7, 9, 10) and a copy of q. Backward: the weight w_k of term k is the
upstream gradient of ``losses[k]``; with g the gradient reaching ``q_out`` (the task
loss), the gradient returned for sample b is (eq. 15, corrected as in DESIGN.md §3)

    (H_b + λ I)⁻¹ (Σ_k w_k,b ∇L_k,b + g_b),   H_b = Σ_k w_k,b J_k,bᵀ J_k,b   (eq. 14)

The losses must enter the total loss linearly with non-negative coefficients;
otherwise H_b is not the Gauss–Newton matrix of the total dynamic loss.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from . import band, stencil
from .residuals import Residual, ResidualContext, RowScaled, default_residuals
from .robot import Robot
from .workers import BatchWorkers

__all__ = ["DynamicsLayer", "StartGradient"]

#: What the start knots q_{-1}, q_0 receive from the block: nothing (as the original
#: op), or the exact, unpreconditioned gradient of the weighted dynamic loss.
StartGradient = Literal["none", "exact"]


class _Backward:
    """Everything the backward needs besides the batch: picklable, so helper processes can run it."""

    def __init__(
        self,
        robot: Robot,
        dt: float,
        terms: Sequence[Residual],
        damping: float,
        start_gradient: StartGradient,
        precondition: bool,
        threads: int | None,
    ) -> None:
        if not terms:
            raise ValueError("a DynamicsLayer needs at least one residual term")
        for t in terms:
            if not isinstance(t, Residual):
                raise ValueError(f"{t!r} does not implement bandprec.Residual (name, offsets, residual, jacobian)")
            stencil.check_offsets(t.offsets)
        names = [t.name for t in terms]
        if len(set(names)) != len(names):
            raise ValueError(f"residual term names must be unique, got {names}")
        self.robot, self.dt, self.terms, self.names = robot, dt, list(terms), names
        self.damping, self.start_gradient, self.precondition, self.threads = damping, start_gradient, precondition, threads

    def context(self, q: np.ndarray, q_start: np.ndarray) -> ResidualContext:
        return ResidualContext(self.robot, self.dt, q, q_start, threads=self.threads)

    def residuals(self, ctx: ResidualContext) -> list[np.ndarray]:
        out = []
        for t in self.terms:
            r = np.asarray(t.residual(ctx), dtype=np.float64)
            if r.ndim != 3 or r.shape[:2] != (ctx.batch, ctx.knots):
                raise ValueError(f"residual {t.name!r} returned shape {r.shape}, expected [B, T+1, m]")
            out.append(r)
        return out

    def linearize(
        self, ctx: ResidualContext, residuals: list[np.ndarray], weights: np.ndarray
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, ...]]]:
        """The weighted linearization, one entry per distinct Jacobian base.

        Each entry is (base ``[B, T+1, m, S, D]``, Gauss–Newton weights Σ w·scale²
        ``[B, T+1, m]``, gradient coefficients Σ w·scale·r ``[B, T+1, m]``, offsets);
        ``weights`` is ``[B, K]``, one column per term.
        """
        groups: dict[int, list] = {}
        for k, (term, r) in enumerate(zip(self.terms, residuals)):
            jac = term.jacobian(ctx)
            if not isinstance(jac, RowScaled):
                jac = RowScaled(np.ones(r.shape), np.asarray(jac, dtype=np.float64))
            expected = r.shape + (len(term.offsets), ctx.robot.dof)
            try:
                shape_ok = np.broadcast_shapes(jac.base.shape, expected) == expected
                shape_ok &= np.broadcast_shapes(jac.scale.shape, r.shape) == r.shape
            except ValueError:
                shape_ok = False
            if not shape_ok:
                raise ValueError(
                    f"residual {term.name!r} returned a Jacobian of shape {jac.base.shape}, expected {expected}"
                )
            w = weights[:, k, None, None]
            entry = groups.setdefault(id(jac.base), [jac.base, 0.0, 0.0, tuple(term.offsets), expected])
            if entry[3] != tuple(term.offsets):
                raise ValueError(f"residual {term.name!r} shares a Jacobian base with a term of other offsets")
            entry[1] = entry[1] + w * jac.scale**2
            entry[2] = entry[2] + w * jac.scale * r
        return [
            (np.broadcast_to(base, shape), np.broadcast_to(gn, shape[:3]), np.broadcast_to(c, shape[:3]), offs)
            for base, gn, c, offs, shape in groups.values()
        ]

    def gradients(
        self,
        ctx: ResidualContext,
        residuals: list[np.ndarray],
        weights: np.ndarray,
        task: np.ndarray,
        want_start: bool,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The gradients for q ``[B, T, D]`` and q_start ``[B, 2, D]`` (or None)."""
        n = ctx.q.shape[1]
        with_start = want_start and self.start_gradient == "exact"
        h_stencils, g_stencils = [], []
        grad_start = np.zeros(ctx.q_start.shape) if with_start else None
        for base, gn_weight, coeff, offsets in self.linearize(ctx, residuals, weights):
            if not gn_weight.any():  # e.g. a limit term with no active limit: adds nothing to H or g
                continue
            free, start_jac = stencil.fold_boundary(base, offsets, start=with_start)
            first = offsets[0] - 1  # slot s of row t is free knot t + offsets[0] + s = unknown t + offsets[0] + s - 1
            h_stencils.append((free, gn_weight, first))
            g_stencils.append((free, coeff, first))
            if grad_start is not None:
                grad_start += np.einsum("btmsd,btm->bsd", start_jac, coeff)
        grad = band.gradient(g_stencils, n) + task if g_stencils else task.copy()
        if self.precondition:
            if not h_stencils:  # H = 0: every weight is zero
                if not self.damping:
                    raise band.NotPositiveDefiniteError(0, 1, n * ctx.robot.dof)
                return grad / self.damping, grad_start
            ab = band.gauss_newton(h_stencils, n)
            bsz, d = grad.shape[0], grad.shape[2]
            grad = band.solve(ab, grad.reshape(bsz, n * d), damping=self.damping).reshape(grad.shape)
        return grad, grad_start

    def __call__(
        self, q: np.ndarray, q_start: np.ndarray, weights: np.ndarray, task: np.ndarray, want_start: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The whole backward of a batch from scratch (what a helper process runs)."""
        ctx = self.context(q, q_start)
        return self.gradients(ctx, self.residuals(ctx), weights, task, want_start)


class _DynamicsFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, q: torch.Tensor, q_start: torch.Tensor, layer: DynamicsLayer) -> tuple[torch.Tensor, ...]:
        spec = layer._spec
        rctx = spec.context(q.detach().cpu().numpy(), q_start.detach().cpu().numpy())
        residuals = spec.residuals(rctx)
        losses = [0.5 * np.einsum("btm,btm->b", r, r) for r in residuals]
        ctx.state = (layer, rctx, residuals)
        ctx.device = q.device
        return (q.clone(),) + tuple(torch.from_numpy(loss).to(q.device) for loss in losses)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_q: torch.Tensor, *grad_losses: torch.Tensor) -> tuple[Any, ...]:
        layer, rctx, residuals = ctx.state
        weights = torch.stack([g.detach().to("cpu", torch.float64) for g in grad_losses], dim=1).numpy()  # [B, K]
        _check_weights(weights, layer.names)
        task = grad_q.detach().to("cpu", torch.float64).numpy()
        if not np.all(np.isfinite(task)):
            raise ValueError("the gradient reaching q_out (the task loss) is not finite")
        grad_q_out, grad_start = layer._gradients(rctx, residuals, weights, task, ctx.needs_input_grad[1])
        ctx.state = None
        grad_q_t = torch.from_numpy(grad_q_out).to(ctx.device)
        grad_s_t = None if grad_start is None else torch.from_numpy(grad_start).to(ctx.device)
        return grad_q_t, grad_s_t, None


def _check_weights(weights: np.ndarray, names: list[str]) -> None:
    for k, name in enumerate(names):
        w = weights[:, k]
        if not np.all(np.isfinite(w)):
            raise ValueError(f"the weight of loss {name!r} (its upstream gradient) is not finite")
        if np.any(w < 0):
            raise ValueError(
                f"the weight of loss {name!r} is negative ({w.min():g}); the dynamics losses must enter "
                "the total loss linearly with non-negative weights"
            )


class DynamicsLayer(nn.Module):
    """The robot dynamics block of Fig. 2 with its inverse Gauss–Newton preconditioner.

    Args:
        robot: the robot (limits, armature).
        dt: knot spacing ΔT in seconds (the paper: 0.008).
        torque_limit_fraction: c_τ* of eq. 9.
        velocity_limit_fraction: c_q̇* of eq. 10.
        damping: λ ≥ 0 added to the diagonal of every H_b.
        residuals: the residual terms (default: effort, torque limit, velocity limit).
        start_gradient: ``"none"`` (q_start gets no gradient from the block, as the
            original op) or ``"exact"`` (the plain gradient Σ_k w_k ∂L_k/∂q_start).
        precondition: if false, the backward returns the plain gradient
            Σ_k w_k ∇L_k + g (the same loss, no H⁻¹), to measure what H⁻¹ is worth.
        threads: threads for Pinocchio's ``rneaInParallel`` (default: usable cores).
        workers: helper processes that take shares of the batch in the backward
            (0: all in this process); see :mod:`bandprec.workers`.
    """

    def __init__(
        self,
        robot: Robot,
        *,
        dt: float,
        torque_limit_fraction: float = 0.9,
        velocity_limit_fraction: float = 0.9,
        damping: float = 0.0,
        residuals: Sequence[Residual] | None = None,
        start_gradient: StartGradient = "none",
        precondition: bool = True,
        threads: int | None = None,
        workers: int = 0,
    ) -> None:
        super().__init__()
        if not isinstance(robot, Robot):
            raise ValueError(f"robot must be a bandprec.Robot, got {type(robot).__name__}")
        if isinstance(dt, bool) or not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        if isinstance(damping, bool) or not (isinstance(damping, (int, float)) and np.isfinite(damping) and damping >= 0):
            raise ValueError(f"damping must be a non-negative number, got {damping!r}")
        if start_gradient not in ("none", "exact"):
            raise ValueError(f"start_gradient must be 'none' or 'exact', got {start_gradient!r}")
        if threads is not None and (int(threads) != threads or threads < 1):
            raise ValueError(f"threads must be a positive integer, got {threads!r}")
        if isinstance(workers, bool) or int(workers) != workers or workers < 0:
            raise ValueError(f"workers must be a non-negative integer, got {workers!r}")
        if residuals is None:
            residuals = default_residuals(torque_limit_fraction, velocity_limit_fraction)
        self._spec = _Backward(robot, float(dt), residuals, float(damping), start_gradient, bool(precondition), threads)
        self.workers = int(workers)
        self._pool = BatchWorkers(self._spec, self.workers) if self.workers else None

    robot = property(lambda self: self._spec.robot, doc="The robot.")
    dt = property(lambda self: self._spec.dt, doc="Knot spacing ΔT in seconds.")
    damping = property(lambda self: self._spec.damping, doc="λ of (H + λI).")
    start_gradient = property(lambda self: self._spec.start_gradient, doc="See :data:`StartGradient`.")
    precondition = property(lambda self: self._spec.precondition, doc="Whether the backward applies H⁻¹.")

    @property
    def names(self) -> list[str]:
        """The keys of ``losses``, one per residual term."""
        return list(self._spec.names)

    @property
    def half_bandwidth(self) -> int:
        """u of the Gauss–Newton band: S·D - 1 for the widest stencil S (3D - 1 for the paper's terms)."""
        return max(len(t.offsets) for t in self._spec.terms) * self.robot.dof - 1

    def forward(self, q: torch.Tensor, q_start: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``q`` ``[B, T, D]`` (q_1..q_T), ``q_start`` ``[B, 2, D]`` (q_{-1}, q_0) or ``[B, D]`` (at rest).

        Returns ``(q_out, losses)``: ``q_out`` equals ``q`` and must be what the task loss
        uses; ``losses[name]`` is the unweighted loss ½ Σ_t ‖r_t‖² of each term, ``[B]``.
        """
        q_start = self._check_input(q, q_start)
        outputs = _DynamicsFunction.apply(q, q_start, self)
        return outputs[0], dict(zip(self._spec.names, outputs[1:]))

    def _check_input(self, q: Any, q_start: Any) -> torch.Tensor:
        d = self.robot.dof
        for name, x in (("q", q), ("q_start", q_start)):
            if not isinstance(x, torch.Tensor):
                raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
            if x.dtype != torch.float64:
                raise ValueError(f"{name} must be float64 (the dynamics are badly conditioned), got {x.dtype}")
        if q.ndim != 3 or q.shape[2] != d:
            raise ValueError(f"q must have shape [B, T, {d}] (batch, knots, joints), got {list(q.shape)}")
        if q.shape[1] < 2:
            raise ValueError(f"q needs at least T = 2 knots, got T = {q.shape[1]}")
        if q.shape[0] < 1:
            raise ValueError("q holds no trajectory (batch size 0)")
        bsz = q.shape[0]
        if q_start.shape == (bsz, d):
            q_start = q_start.unsqueeze(1).expand(bsz, 2, d)
        elif q_start.shape != (bsz, 2, d):
            raise ValueError(
                f"q_start must have shape [{bsz}, 2, {d}] (q_-1, q_0) or [{bsz}, {d}] (at rest), got {list(q_start.shape)}"
            )
        if not torch.isfinite(q).all():
            raise ValueError("q contains NaN or Inf")
        if not torch.isfinite(q_start).all():
            raise ValueError("q_start contains NaN or Inf")
        return q_start

    def _gradients(
        self,
        rctx: ResidualContext,
        residuals: list[np.ndarray],
        weights: np.ndarray,
        task: np.ndarray,
        want_start: bool,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The backward of the batch, its shares spread over the helper processes."""
        if self._pool is None or rctx.batch < 2:
            return self._spec.gradients(rctx, residuals, weights, task, want_start)
        *theirs, own = self._pool.shares(rctx.batch)
        busy = [k for k, sl in enumerate(theirs) if sl.stop > sl.start]
        for k in busy:
            sl = theirs[k]
            self._pool.submit(k, rctx.q[sl], rctx.q_start[sl], weights[sl], task[sl], want_start)
        jobs = [(None, own.start)] + [(k, theirs[k].start) for k in busy]  # own share while the helpers work
        parts, errors = [], []
        for k, start in jobs:  # every helper's reply is collected, even after an error
            try:
                if k is None:
                    sub = rctx.subset(own)
                    part = self._spec.gradients(sub, [r[own] for r in residuals], weights[own], task[own], want_start)
                else:
                    part = self._pool.result(k)
                parts.append((start, part))
            except band.NotPositiveDefiniteError as exc:  # name the sample in the whole batch
                errors.append(band.NotPositiveDefiniteError(exc.sample + start, exc.minor, exc.size))
            except Exception as exc:
                errors.append(exc)
        if errors:
            raise errors[0]
        parts = [p for _, p in sorted(parts, key=lambda sp: sp[0])]
        grad = np.concatenate([p[0] for p in parts])
        grad_start = None if parts[0][1] is None else np.concatenate([p[1] for p in parts])
        return grad, grad_start

    def close(self) -> None:
        """End the helper processes (if any); they restart when needed."""
        if self._pool is not None:
            self._pool.close()

    def extra_repr(self) -> str:
        return (
            f"robot={self.robot.name}, dt={self.dt}, terms={self.names}, damping={self.damping}, "
            f"start_gradient={self.start_gradient!r}, precondition={self.precondition}, workers={self.workers}"
        )

"""The robot-dynamics block: losses forward, the preconditioned gradient backward (Sec. 4.2, 4.3).

``q_out, losses = layer(q, q_start)``. Forward: the unweighted losses of each residual
term (eqs. 7, 9, 10) and a copy of q. Backward: the weight w_k of term k is the
upstream gradient of ``losses[k]``; with g the gradient reaching ``q_out`` (the task
loss), the gradient returned for sample b is (eq. 15, its typo corrected: the whole
gradient is preconditioned)

    (H_b + λ_b I)⁻¹ (Σ_k w_k,b ∇L_k,b + g_b),   H_b = Σ_k w_k,b J_k,bᵀ J_k,b   (eq. 14)

with λ_b chosen per sample by the trust region (by default, :mod:`bandprec.linalg.trust_region`)
or fixed (:mod:`bandprec.layer.backward`). The losses must enter the total loss linearly with
non-negative coefficients; otherwise H_b is not the Gauss–Newton matrix of the total
dynamic loss.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from bandprec.layer.backward import Backward, Job, Result, StartGradient, check_dt, gives_gradient
from bandprec.layer.step_memory import StepMemory
from bandprec.layer.workers import BatchWorkers, check_workers
from bandprec.linalg import band
from bandprec.linalg.trust_region import TrustRegion
from bandprec.model.robot import Robot
from bandprec.residuals.base import Residual, ResidualContext
from bandprec.residuals.dynamics_terms import default_residuals

__all__ = ["DynamicsLayer", "StartGradient"]


class _DynamicsFunction(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, q: torch.Tensor, q_start: torch.Tensor, layer: DynamicsLayer, data: dict[str, np.ndarray],
        memory: StepMemory | None,
    ) -> tuple[torch.Tensor, ...]:
        spec = layer._spec
        # the forward's own copies: q changed in place before the backward must not change its gradient
        rctx = spec.context(np.array(q.detach().cpu().numpy()), np.array(q_start.detach().cpu().numpy()), data)
        with _overflow_checked():
            residuals = spec.residuals(rctx)
            losses = spec.losses(residuals)
        _check_losses(losses, spec.names)
        ctx.state = (layer, rctx, residuals, memory)
        ctx.plan = None  # the step memory's plan of the first backward, which a second one reuses
        ctx.device = q.device
        return (q.clone(),) + tuple(torch.from_numpy(loss).to(q.device) for loss in losses)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_q: torch.Tensor, *grad_losses: torch.Tensor) -> tuple[Any, ...]:
        layer, rctx, residuals, memory = ctx.state
        weights = torch.stack([g.detach().to("cpu", torch.float64) for g in grad_losses], dim=1).numpy()  # [B, K]
        _check_weights(weights, layer.names)
        task = grad_q.detach().to("cpu", torch.float64).numpy()
        if not np.all(np.isfinite(task)):
            raise ValueError("the gradient reaching q_out (the task loss) is not finite")
        job = Job(rctx.q, rctx.q_start, weights, task, bool(ctx.needs_input_grad[1]), rctx.data)
        with _overflow_checked():
            result, ctx.plan = layer._gradients(rctx, residuals, job, memory, ctx.plan)
        _check_gradients(result)
        grad_q_t = torch.from_numpy(result.grad).to(ctx.device)
        grad_s_t = None if result.grad_start is None else torch.from_numpy(result.grad_start).to(ctx.device)
        return grad_q_t, grad_s_t, None, None, None


def _overflow_checked() -> np.errstate:
    """NumPy's overflow warnings left out where the results are checked for finiteness (below) instead."""
    return np.errstate(over="ignore", invalid="ignore", divide="ignore")


_FAR_OUT = "its numbers overflow float64: the trajectory lies far outside the robot's range of motion"


def _first_bad(*arrays: np.ndarray | None) -> int | None:
    """The first batch element with a NaN or an infinity in any of ``arrays`` ([B, ...] each), or None."""
    bad = np.zeros(len(next(a for a in arrays if a is not None)), dtype=bool)
    for a in arrays:
        if a is not None:
            bad |= ~np.isfinite(a).reshape(len(a), -1).all(axis=1)
    return int(np.argmax(bad)) if bad.any() else None


def _check_losses(losses: list[np.ndarray], names: list[str]) -> None:
    """A finite input whose losses are not finite (q ~ 1e100 rad, say) raises FloatingPointError, not NaN."""
    for loss, name in zip(losses, names):
        b = _first_bad(loss)
        if b is not None:
            raise FloatingPointError(f"the {name!r} loss of batch element {b} is {loss[b]}: {_FAR_OUT}")


def _check_gradients(result: Result) -> None:
    """A backward whose gradient is not finite (a step that overflows) raises FloatingPointError, not NaN."""
    b = _first_bad(result.grad, result.grad_start)
    if b is not None:
        raise FloatingPointError(
            f"the gradient of batch element {b} is not finite: {_FAR_OUT}, or its loss weights or task gradient are "
            "too large"
        )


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
        dt: knot spacing ΔT in seconds (the paper: 0.008), in [:data:`~bandprec.layer.backward.DT_MIN`,
            :data:`~bandprec.layer.backward.DT_MAX`].
        torque_limit_fraction: c_τ* of eq. 9.
        velocity_limit_fraction: c_q̇* of eq. 10.
        damping: λ ≥ 0 added to the diagonal of every H_b: the smallest damping with the
            trust region, the damping itself without.
        trust_region: the per-sample step control (:class:`bandprec.TrustRegion`; default:
            radius 0.1 rad per knot, adaptive); ``None``: the fixed damping of the original op.
        residuals: the residual terms (default: effort, torque limit, velocity limit).
        start_gradient: ``"none"`` (q_start gets no gradient from the block, as the
            original op) or ``"exact"`` (the plain gradient Σ_k w_k ∂L_k/∂q_start).
        precondition: if false, the backward returns the plain gradient
            Σ_k w_k ∇L_k + g (the same loss, no H⁻¹), to measure what H⁻¹ is worth.
        threads: threads of the compiled kernels over the batch (the dynamics, the band assembly, the solves and
            trust-region steps), or of ``rneaInParallel`` on the Python path; default: ``BANDPREC_THREADS``, else
            the usable cores (:mod:`bandprec._native.kernels`).
        workers: helper processes that take shares of the batch in the backward
            (0: all in this process; at most :func:`bandprec.layer.workers.max_workers`); see
            :mod:`bandprec.layer.workers`, also for what happens when a helper fails.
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
        trust_region: TrustRegion | None = TrustRegion(),
    ) -> None:
        super().__init__()
        if not isinstance(robot, Robot):
            raise ValueError(f"robot must be a bandprec.Robot, got {type(robot).__name__}")
        check_dt(dt)
        if isinstance(damping, bool) or not (isinstance(damping, (int, float)) and np.isfinite(damping) and damping >= 0):
            raise ValueError(f"damping must be a non-negative number, got {damping!r}")
        if start_gradient not in ("none", "exact"):
            raise ValueError(f"start_gradient must be 'none' or 'exact', got {start_gradient!r}")
        if threads is not None and (int(threads) != threads or threads < 1):
            raise ValueError(f"threads must be a positive integer, got {threads!r}")
        workers = check_workers(workers)
        if trust_region is not None and not isinstance(trust_region, TrustRegion):
            raise TypeError(f"trust_region must be a bandprec.TrustRegion or None, got {type(trust_region).__name__}")
        if residuals is None:
            residuals = default_residuals(torque_limit_fraction, velocity_limit_fraction)
        self._spec = Backward(
            robot, float(dt), residuals, float(damping), start_gradient, bool(precondition), threads, trust_region
        )
        self.workers = int(workers)
        self._pool = BatchWorkers(self._spec, self.workers) if self.workers else None

    robot = property(lambda self: self._spec.robot, doc="The robot.")
    dt = property(lambda self: self._spec.dt, doc="Knot spacing ΔT in seconds.")
    damping = property(lambda self: self._spec.damping, doc="λ of (H + λI).")
    start_gradient = property(lambda self: self._spec.start_gradient, doc="See :data:`StartGradient`.")
    precondition = property(lambda self: self._spec.precondition, doc="Whether the backward applies H⁻¹.")
    trust_region = property(lambda self: self._spec.trust_region, doc="The step control (None: fixed damping).")
    residuals = property(lambda self: list(self._spec.terms), doc="The residual terms, in the order of ``names``.")

    def new_memory(self) -> StepMemory:
        """A fresh :class:`StepMemory` with this layer's trust-region settings, for a loop that optimizes the same
        samples' trajectories step after step (a per-instance problem): pass it to every call as ``memory=``."""
        tr = self._spec.trust_region
        return StepMemory() if tr is None else StepMemory(memory=tr.memory, adaptive=tr.adaptive)

    @property
    def names(self) -> list[str]:
        """The keys of ``losses``, one per residual term."""
        return list(self._spec.names)

    @property
    def curvature_only(self) -> list[str]:
        """The terms whose loss output is 0 and whose weight only scales their curvature in H."""
        return [t.name for t in self._spec.terms if not gives_gradient(t)]

    @property
    def half_bandwidth(self) -> int:
        """u of the Gauss–Newton band: S·D - 1 for the widest stencil S (3D - 1 for the paper's terms)."""
        return max(len(t.offsets) for t in self._spec.terms) * self.robot.dof - 1

    def forward(
        self, q: torch.Tensor, q_start: torch.Tensor, data: Mapping[str, torch.Tensor | np.ndarray] | None = None,
        *, memory: StepMemory | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``q`` ``[B, T, D]`` (q_1..q_T), ``q_start`` ``[B, 2, D]`` (q_{-1}, q_0) or ``[B, D]`` (at rest).

        ``data``: per-sample task data for task residual terms (``[B, ...]`` each, e.g. a target
        and a time for :class:`bandprec.FramePosition`); it receives no gradient.
        ``memory``: the caller's :class:`StepMemory` (:meth:`new_memory`), which the backward reads and updates:
        the per-sample radii and task curvature of a per-instance loop, and the steps of the last backward
        (``memory.last_steps``). Without one, every backward starts from the initial radius and H alone (what
        training a network gets anyway: its samples never move along their own steps); the layer itself keeps
        nothing across calls, so one layer may serve several threads.
        Returns ``(q_out, losses)``: ``q_out`` equals ``q`` and must be what the task loss
        uses; ``losses[name]`` is the unweighted loss ½ Σ_t ‖r_t‖² of each term, ``[B]``
        (0 for a curvature-only term, whose weight only scales its curvature in H).
        """
        q_start = self._check_input(q, q_start)
        arrays = self._check_data(data, q.shape[0])
        if memory is not None and not isinstance(memory, StepMemory):
            raise TypeError(f"memory must be a bandprec.StepMemory (layer.new_memory()) or None, got {type(memory).__name__}")
        outputs = _DynamicsFunction.apply(q, q_start, self, arrays, memory)
        return outputs[0], dict(zip(self._spec.names, outputs[1:]))

    @staticmethod
    def _check_data(data: Mapping[str, Any] | None, batch: int) -> dict[str, np.ndarray]:
        arrays = {}
        for key, value in (data or {}).items():
            if isinstance(value, torch.Tensor):
                value = value.detach().to("cpu", torch.float64).numpy()
            arr = np.array(value, dtype=np.float64)  # a copy, as of q: the backward sees the forward's data
            if arr.ndim == 0 or arr.shape[0] != batch:
                raise ValueError(f"data[{key!r}] must have one entry per trajectory ([{batch}, ...]), got shape {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"data[{key!r}] contains NaN or Inf")
            arrays[str(key)] = arr
        return arrays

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
        self, rctx: ResidualContext, residuals: list[np.ndarray], job: Job, memory: StepMemory | None,
        plan: tuple | None = None,
    ) -> tuple[Result, tuple | None]:
        """The backward of the batch: the caller's step memory's radii and curvature in, its record out; and the plan.

        ``plan``: the (radius, low_rank, taken) of an earlier backward through the same forward. A
        second backward reuses it and teaches the memory nothing, so that it gives the same result.
        """
        if memory is None or self._spec.trust_region is None or not self._spec.precondition:
            return self._backward(rctx, residuals, job), None
        again = plan is not None
        if not again:
            bsz = rctx.batch
            initial = self._spec.trust_region.radius * np.sqrt(rctx.q.shape[1])
            plan = memory.plan(
                rctx.q.reshape(bsz, -1), job.task.reshape(bsz, -1), self._spec.own_loss(residuals, job.weights),
                job.weights, initial,
            )
        radius, low_rank, taken = plan
        result = self._backward(rctx, residuals, job._replace(radius=radius, low_rank=low_rank, taken=taken))
        if not again:
            memory.record(result.steps, result.gradient_dot_step, result.radius)
        return result, plan

    def _backward(self, rctx: ResidualContext, residuals: list[np.ndarray], job: Job) -> Result:
        """The backward of the batch, its shares spread over the helper processes."""
        if self._pool is None or rctx.batch < 2:
            return self._spec.run(job, rctx, residuals)
        *theirs, own = self._pool.shares(rctx.batch)
        busy = [k for k, sl in enumerate(theirs) if sl.stop > sl.start]
        jobs = [(None, own.start)] + [(k, theirs[k].start) for k in busy]  # own share while the helpers work
        parts, errors = [], []
        try:
            for k in busy:
                self._pool.submit(k, job.share(theirs[k]))
            for k, start in jobs:  # every helper's reply is collected, even after an error
                try:
                    if k is None:
                        part = self._spec.run(job.share(own), rctx.subset(own), [r[own] for r in residuals])
                    else:
                        part = self._pool.result(k)
                    parts.append((start, part))
                except band.NotPositiveDefiniteError as exc:  # name the sample in the whole batch
                    errors.append(band.NotPositiveDefiniteError(exc.sample + start, exc.minor, exc.size, exc.reason))
                except Exception as exc:
                    errors.append(exc)
        except BaseException:  # an interrupt (or a failed submit): no helper may keep a reply for a later call
            self._pool.cancel()
            raise
        if errors:
            raise errors[0]
        return Result.concatenate([p for _, p in sorted(parts, key=lambda sp: sp[0])])

    def close(self) -> None:
        """End the helper processes (if any); they restart when needed."""
        if self._pool is not None:
            self._pool.close()

    def extra_repr(self) -> str:
        return (
            f"robot={self.robot.name}, dt={self.dt}, terms={self.names}, damping={self.damping}, "
            f"start_gradient={self.start_gradient!r}, precondition={self.precondition}, "
            f"trust_region={self.trust_region}, workers={self.workers}"
        )

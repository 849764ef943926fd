"""The compiled path of :class:`bandprec.model.kinematics.Kinematics`: Pinocchio's frame kinematics as autograd functions.

``bandprec._native._kernels.Kinematics`` (``src/bandprec/_native/csrc/kinematics.cpp``) evaluates, for a batch of
configurations ``[N, D]`` on its own threads with the GIL released, a frame's placement (p, R), its
``LOCAL_WORLD_ALIGNED`` Jacobian J and its velocity J(q) q̇ with ∂(J q̇)/∂q, using Pinocchio's own
``forwardKinematics``, ``computeJointJacobians`` + ``getFrameJacobian`` and
``computeForwardKinematicsDerivatives`` + ``getFrameVelocityDerivatives``. The task losses need these
at the catch time and over the knots (eqs. 16–18). :func:`placement` and :func:`velocity` wrap them
as ``torch.autograd.Function``\\ s whose backward comes from the Jacobians:

* ∂p/∂q = J_lin, and ∂R/∂q_j = [ω_j]× R, ω_j the j-th angular column of J: for an upstream G of R,
  ⟨G, [ω_j]× R⟩ = ω_j · vex(A − Aᵀ) with A = R Gᵀ, vex picking (A₂₃, A₃₁, A₁₂);
* ∂(J q̇)/∂q from Pinocchio's velocity derivatives, ∂(J q̇)/∂q̇ = J.

The backward is first order only (``once_differentiable``: a double backward raises). The kernel is
made once per :class:`~bandprec.model.kinematics.Kinematics` and checked against Pinocchio's Python
bindings on random states (:func:`make_kernel`); ``BANDPREC_KERNELS`` picks the path as for the
dynamics (:func:`bandprec._native.kernels.mode`).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import torch
from torch import Tensor
from torch.autograd.function import FunctionCtx, once_differentiable

from bandprec._native import kernels

__all__ = ["MIN_SHARE", "jacobian", "make_kernel", "placement", "thread_count", "velocity"]

#: Fewest states per thread: below it, starting a thread costs more than it saves.
MIN_SHARE = 64


def thread_count(threads: int, n: int) -> int:
    """Threads for a batch of ``n`` states: at most ``threads``, and at least :data:`MIN_SHARE` states each."""
    return max(1, min(threads, n // MIN_SHARE))


def _check(k: object, model: pin.Model, frames: list[tuple[int, np.ndarray, np.ndarray]]) -> str | None:
    """Compare ``k`` with Pinocchio's Python bindings on random states; the disagreement, if any."""
    rng = np.random.default_rng(0)
    n, d = 3, model.nv
    q, v = rng.uniform(-2.0, 2.0, (n, d)), rng.uniform(-2.0, 2.0, (n, d))
    data = model.createData()
    p, R, J = np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 6, d))
    twist = np.empty((n, 6))
    for fid, (parent, rotation, translation) in enumerate(frames):
        k.placement(q, [fid], p[:, None], R[:, None], J[:, None], 1)
        k.velocity(q, v, fid, twist, None, None, 1)
        for i in range(n):
            pin.forwardKinematics(model, data, q[i], v[i])
            pin.computeJointJacobians(model, data, q[i])
            placement = pin.SE3(rotation, translation)
            oMf = data.oMi[parent] * placement
            want_j = pin.getFrameJacobian(model, data, parent, placement, pin.LOCAL_WORLD_ALIGNED)
            want_v = want_j @ v[i]
            for got, ref in ((p[i], oMf.translation), (R[i], oMf.rotation), (J[i], want_j), (twist[i], want_v)):
                error = kernels.disagreement(got, np.asarray(ref))
                if error is not None:
                    return f"the compiled kinematics disagree with Pinocchio's Python bindings by {error:.3g} at frame {fid}"
    return None


def make_kernel(model: pin.Model, frames: list[tuple[int, np.ndarray, np.ndarray]]) -> object | str:
    """The compiled kinematics of ``model`` with ``frames`` (parent joint, rotation, translation), checked;
    or why it cannot be made (the extension is missing, a joint type is unsupported, the check failed)."""
    if not kernels.available() or kernels._kernels is None:
        return str(kernels.why_unavailable())
    arrays = kernels._model_arrays(model)
    if isinstance(arrays, str):
        return arrays
    if model.nv == 0:
        return "the model has no joints"
    made = kernels._kernels.Kinematics(
        **arrays,
        frame_parents=np.array([f[0] for f in frames], dtype=np.float64),
        frame_rotations=np.array([f[1] for f in frames], dtype=np.float64).reshape(len(frames), 3, 3),
        frame_translations=np.array([f[2] for f in frames], dtype=np.float64).reshape(len(frames), 3),
    )
    return _check(made, model, frames) or made


def _array(t: Tensor) -> np.ndarray:
    return t.detach().numpy()


def _vex_skew(A: Tensor) -> Tensor:
    """vex(A − Aᵀ) ``[N, 3]``: (A₂₃ − A₃₂, A₃₁ − A₁₃, A₁₂ − A₂₁), so that tr([ω]× A) = ω · vex(A − Aᵀ)."""
    return torch.stack([A[:, 1, 2] - A[:, 2, 1], A[:, 2, 0] - A[:, 0, 2], A[:, 0, 1] - A[:, 1, 0]], dim=-1)


def _transpose_times(J: Tensor, g: Tensor) -> Tensor:
    """Jᵀ g per state: J ``[N, 6, D]``, g ``[N, 6]`` → ``[N, D]``."""
    return torch.bmm(g.unsqueeze(1), J).squeeze(1)


class _Placement(torch.autograd.Function):
    """(p, R) ``[N, F, 3]``, ``[N, F, 3, 3]`` of F frames at q ``[N, D]`` (eqs. 16, 18); backward through the
    frame Jacobians."""

    @staticmethod
    def forward(ctx: FunctionCtx, q: Tensor, kernel: object, frames: list[int], threads: int) -> tuple[Tensor, Tensor]:
        n, d = q.shape
        f = len(frames)
        p, R = q.new_empty(n, f, 3), q.new_empty(n, f, 3, 3)
        J = q.new_empty(n, f, 6, d) if ctx.needs_input_grad[0] else None
        kernel.placement(_array(q), frames, _array(p), _array(R), None if J is None else _array(J), threads)
        if J is not None:
            ctx.save_for_backward(R, J)
        return p, R

    @staticmethod
    @once_differentiable
    def backward(ctx: FunctionCtx, grad_p: Tensor, grad_R: Tensor) -> tuple[Tensor, None, None, None]:
        R, J = ctx.saved_tensors
        n, f, _, d = J.shape
        w = _vex_skew(torch.bmm(R.reshape(n * f, 3, 3), grad_R.reshape(n * f, 3, 3).transpose(1, 2)))  # ⟨G, [ω_j]× R⟩ = ω_j · w
        g = torch.cat([grad_p.reshape(n * f, 3), w], dim=-1).reshape(n, 1, f * 6)
        return torch.bmm(g, J.reshape(n, f * 6, d)).squeeze(1), None, None, None


class _Velocity(torch.autograd.Function):
    """The frame's twist J(q) q̇ at (q, q̇) ``[N, D]`` as (v, ω) (eq. 17); backward through ∂(J q̇)/∂q and J."""

    @staticmethod
    def forward(ctx: FunctionCtx, q: Tensor, qdot: Tensor, kernel: object, frame: int, threads: int) -> tuple[Tensor, Tensor]:
        n, d = q.shape
        twist = q.new_empty(n, 6)
        dq = q.new_empty(n, 6, d) if ctx.needs_input_grad[0] else None
        J = q.new_empty(n, 6, d) if ctx.needs_input_grad[1] else None
        kernel.velocity(_array(q), _array(qdot), frame, _array(twist), None if dq is None else _array(dq),
                        None if J is None else _array(J), threads)
        ctx.save_for_backward(dq, J)
        return twist[:, :3].clone(), twist[:, 3:].clone()

    @staticmethod
    @once_differentiable
    def backward(ctx: FunctionCtx, grad_v: Tensor, grad_w: Tensor) -> tuple[Tensor | None, Tensor | None, None, None, None]:
        dq, J = ctx.saved_tensors
        g = torch.cat([grad_v, grad_w], dim=-1)
        return (None if dq is None else _transpose_times(dq, g), None if J is None else _transpose_times(J, g),
                None, None, None)


def _flat(q: Tensor) -> Tensor:
    return q.reshape(-1, q.shape[-1]).contiguous()


def placement(kernel: object, q: Tensor, frames: list[int], threads: int) -> tuple[Tensor, Tensor]:
    """World positions ``[..., F, 3]`` and rotations ``[..., F, 3, 3]`` of ``frames`` at q ``[..., D]`` (float64, CPU)."""
    batch, flat = q.shape[:-1], _flat(q)
    n, f = thread_count(threads, flat.shape[0]), len(frames)
    if torch.is_grad_enabled() and q.requires_grad:
        p, R = _Placement.apply(flat, kernel, list(frames), n)
    else:
        p, R = flat.new_empty(flat.shape[0], f, 3), flat.new_empty(flat.shape[0], f, 3, 3)
        kernel.placement(_array(flat), list(frames), _array(p), _array(R), None, n)
    return p.reshape(*batch, f, 3), R.reshape(*batch, f, 3, 3)


def jacobian(kernel: object, q: Tensor, frame: int, threads: int) -> Tensor:
    """The ``LOCAL_WORLD_ALIGNED`` frame Jacobian ``[..., 6, D]`` at q ``[..., D]``, not differentiable."""
    batch, flat = q.shape[:-1], _flat(q).detach()
    m, d = flat.shape
    p, R, J = flat.new_empty(m, 1, 3), flat.new_empty(m, 1, 3, 3), flat.new_empty(m, 1, 6, d)
    kernel.placement(_array(flat), [frame], _array(p), _array(R), _array(J), thread_count(threads, m))
    return J.reshape(*batch, 6, d)


def velocity(kernel: object, q: Tensor, qdot: Tensor, frame: int, threads: int) -> tuple[Tensor, Tensor]:
    """Linear and angular velocity ``[..., 3]`` of ``frame`` in world axes at (q, q̇) (broadcast, float64, CPU)."""
    q, qdot = torch.broadcast_tensors(q, qdot)
    batch, flat_q, flat_v = q.shape[:-1], _flat(q), _flat(qdot)
    n = thread_count(threads, flat_q.shape[0])
    if torch.is_grad_enabled() and (q.requires_grad or qdot.requires_grad):
        v, w = _Velocity.apply(flat_q, flat_v, kernel, frame, n)
    else:
        twist = flat_q.new_empty(flat_q.shape[0], 6)
        kernel.velocity(_array(flat_q), _array(flat_v), frame, _array(twist), None, None, n)
        v, w = twist[:, :3], twist[:, 3:]
    return v.reshape(*batch, 3), w.reshape(*batch, 3)

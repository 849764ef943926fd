"""Batched inverse dynamics τ(q, q̇, q̈) and its analytic partial derivatives, from Pinocchio (eq. 7).

Two paths compute the same numbers (bit for bit on the robots tested): the compiled kernels of
:mod:`bandprec._native.kernels` (the default where they are built: threads over the batch, the GIL
released), and the Python reference path (``rneaInParallel`` and one ``computeRNEADerivatives``
call per state from Python), which ``BANDPREC_KERNELS=python`` forces.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from bandprec._native import kernels
from bandprec._native.kernels import default_threads
from bandprec.model.robot import Robot

__all__ = ["default_threads", "torque", "torque_derivatives", "torque_jacobian"]


def _states(q: np.ndarray, v: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(x, dtype=np.float64) for x in (q, v, a))


def torque(robot: Robot, q: np.ndarray, v: np.ndarray, a: np.ndarray, *, threads: int | None = None) -> np.ndarray:
    """τ = RNEA(q, v, a) + armature ⊙ a for ``[N, D]`` arrays: ``[N, D]`` (``threads``: default :func:`default_threads`)."""
    n = kernels.threads(threads)
    q, v, a = _states(q, v, a)
    out = np.empty(q.shape, order="C")
    k = kernels.kernel(robot)
    if k is not None:
        k.rnea(q, v, a, out, n)
        return out
    # [N, D] C-contiguous transposed is the [D, N] column-major layout Pinocchio expects: no copies.
    pin.rneaInParallel(n, robot.model_pool(n), q.T, v.T, a.T, out.T)
    return out


def torque_derivatives(
    robot: Robot, q: np.ndarray, v: np.ndarray, a: np.ndarray, *, threads: int | None = None
) -> np.ndarray:
    """∂τ/∂q, ∂τ/∂v, ∂τ/∂a (= M + diag(armature)) for ``[N, D]`` arrays: ``[N, 3, D, D]``.

    Compiled: ``threads`` threads over the batch, the GIL released. Python reference: one
    ``computeRNEADerivatives`` call per state (Pinocchio has no batched version), ``threads`` unused.
    """
    n = kernels.threads(threads)
    model = robot.model
    out = np.empty((q.shape[0], 3, model.nv, model.nv))
    k = kernels.kernel(robot)
    if k is not None:
        k.rnea_derivatives(*_states(q, v, a), out, n)
        return out
    data, derivatives = robot.data, pin.computeRNEADerivatives
    for i, (qi, vi, ai) in enumerate(zip(q, v, a)):
        out[i] = derivatives(model, data, qi, vi, ai)
    return out


def torque_jacobian(
    robot: Robot, q: np.ndarray, v: np.ndarray, a: np.ndarray, coef: np.ndarray, *, threads: int | None = None
) -> np.ndarray:
    """Σ_k coef[k, s] ∂τ/∂x_k (x = q, v, a) for ``[N, D]`` states and stencil coefficients ``coef`` ``[3, S]``:
    ``[N, D, S, D]``, out[i, :, s, :] the derivative of τ_i w.r.t. the knot of slot s (eqs. 5–7).

    Compiled: fused into the derivative loop (no ``[N, 3, D, D]`` array). Python reference: from
    :func:`torque_derivatives` by one batched product.
    """
    n = kernels.threads(threads)
    coef = np.ascontiguousarray(coef, dtype=np.float64)
    d, slots = robot.dof, coef.shape[1]
    k = kernels.kernel(robot)
    if k is not None:
        out = np.empty((q.shape[0], d, slots, d))
        k.torque_jacobian(*_states(q, v, a), coef, out, n)
        return out
    der = torque_derivatives(robot, q, v, a, threads=n)  # [N, 3, D, D]: dq, dv, da
    return np.matmul(coef.T, der.reshape(-1, 3, d * d)).reshape(-1, slots, d, d).transpose(0, 2, 1, 3)

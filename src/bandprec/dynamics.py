"""Batched inverse dynamics τ(q, q̇, q̈) and its analytic partial derivatives, from Pinocchio (eq. 7)."""

from __future__ import annotations

import os

import numpy as np
import pinocchio as pin

from .robot import Robot

__all__ = ["default_threads", "torque", "torque_derivatives"]


def default_threads() -> int:
    """Threads for ``rneaInParallel``: ``BANDPREC_THREADS`` if set, else the number of usable cores."""
    env = os.environ.get("BANDPREC_THREADS")
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"BANDPREC_THREADS must be a positive integer, got {env!r}") from None
        if n < 1:
            raise ValueError(f"BANDPREC_THREADS must be a positive integer, got {env!r}")
        return n
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def torque(robot: Robot, q: np.ndarray, v: np.ndarray, a: np.ndarray, *, threads: int | None = None) -> np.ndarray:
    """τ = RNEA(q, v, a) + armature ⊙ a for ``[N, D]`` arrays, through ``rneaInParallel``: ``[N, D]``."""
    n = threads or default_threads()
    out = np.empty(q.shape, order="C")
    # [N, D] C-contiguous transposed is the [D, N] column-major layout Pinocchio expects: no copies.
    pin.rneaInParallel(n, robot.model_pool(n), *(np.ascontiguousarray(x).T for x in (q, v, a)), out.T)
    return out


def torque_derivatives(robot: Robot, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    """∂τ/∂q, ∂τ/∂v, ∂τ/∂a (= M + diag(armature)) for ``[N, D]`` arrays: ``[N, 3, D, D]``.

    One ``computeRNEADerivatives`` call per state (Pinocchio has no batched version).
    """
    model, data = robot.model, robot.data
    derivatives = pin.computeRNEADerivatives
    out = np.empty((q.shape[0], 3, model.nv, model.nv))
    for i, (qi, vi, ai) in enumerate(zip(q, v, a)):
        out[i] = derivatives(model, data, qi, vi, ai)
    return out

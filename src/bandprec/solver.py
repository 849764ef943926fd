"""Per-instance trajectory optimization on the layer's machinery: no network, one trajectory per sample.

:func:`solve` minimizes, for each sample b independently,

    f_b(q) = Σ_k w_k L_k(q) + task_loss(q)_b

over the free knots q_1..q_T with the start fixed: L_k are residual terms (the dynamics of
eqs. 7–11 and any task terms in residual form, e.g. :class:`bandprec.FramePosition`), and
``task_loss`` is any torch function of the trajectory. Each iteration is a trust-region
Gauss–Newton step: H of all residual terms (eq. 14, banded), plus the curvature of
``task_loss`` learned from secant pairs of its gradient (:mod:`bandprec.layer.step_memory`), solved by
:func:`bandprec.linalg.trust_region.trust_region_steps`; the step is accepted where the true loss
falls, and each sample's radius follows the ratio of actual to predicted decrease.
"""

from __future__ import annotations

import numbers
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from bandprec.layer.backward import Backward, gives_gradient
from bandprec.layer.step_memory import low_rank_curvature, next_radius
from bandprec.linalg.trust_region import trust_region_steps
from bandprec.model.robot import Robot
from bandprec.residuals.base import Residual
from bandprec.residuals.dynamics_terms import PAPER_DYNAMICS_WEIGHTS, default_residuals

__all__ = ["Solution", "solve"]


@dataclass
class Solution:
    """What :func:`solve` returns: the optimized trajectories and how the optimization went, per sample b.

    Attributes:
        q: ``[B, T, D]`` float64, the optimized free knots q_1..q_T (the start stays as given).
        loss: ``[B]``, the final f_b = Σ_k w_k L_k + task_loss (module docstring) at ``q``.
        initial_loss: ``[B]``, f_b at the initial guess; ``initial_loss - loss`` is what the solve gained.
        iterations: ``[B]`` int, the accepted trust-region steps of each sample (rejected ones not counted).
        converged: ``[B]`` bool, True where an accepted step lowered f_b by less than ``tolerance`` relative to
            it, or where the trust radius shrank to nothing; False where ``max_iterations`` ran out first.
        seconds: the wall time of the whole solve (all samples together), in seconds.
        history: f (``[B]``) at the initial guess and after every iteration (``history[0]`` is ``initial_loss``,
            ``history[-1]`` is ``loss``); a rejected step repeats the previous value.
    """

    q: np.ndarray  #: [B, T, D] the optimized free knots
    loss: np.ndarray  #: [B] the final f_b
    initial_loss: np.ndarray  #: [B] f_b at the initial guess
    iterations: np.ndarray  #: [B] accepted steps
    #: [B] bool: a stationary point (a local minimum of f_b; it may still hold a large loss, as for a target
    #: out of reach that the arm points at): a step inside the trust region lowered f_b by less than the
    #: tolerance relative to it, or no step is accepted down to a vanishing radius
    converged: np.ndarray
    seconds: float  #: wall time of the whole solve
    history: list[np.ndarray] = field(default_factory=list)  #: f after every iteration, [B] each


def solve(
    robot: Robot,
    q: np.ndarray | torch.Tensor,
    q_start: np.ndarray | torch.Tensor,
    *,
    dt: float,
    task_loss: Callable[[torch.Tensor], torch.Tensor] | None = None,
    residuals: Sequence[Residual] | None = None,
    weights: Mapping[str, float] | None = None,
    data: Mapping[str, np.ndarray | torch.Tensor] | None = None,
    max_iterations: int = 200,
    tolerance: float = 1e-10,
    radius: float = 0.1,
    memory: int = 8,
) -> Solution:
    """Minimize f_b (module docstring) from the initial guess ``q`` ``[B, T, D]``.

    ``q_start``: ``[B, D]`` (at rest) or ``[B, 2, D]``. ``residuals``: the residual terms
    (default: the paper's three, eqs. 7, 9, 10); ``weights``: one per term name (default
    1, 1, 5 for the paper's terms, 1 for others); curvature-only terms (``gradient=False``)
    add curvature for a part of ``task_loss`` and are weighted like it. ``task_loss(q)`` maps
    a float64 tensor ``[B, T, D]`` to ``[B]``. ``data``: per-sample data of task terms.
    ``radius``: the initial trust radius in radians per knot; ``memory``: secant pairs kept
    for the curvature of ``task_loss``. A sample has converged once an accepted step inside its
    trust region (not cut short by the radius) lowers its loss by less than ``tolerance``
    relative to it. ``q``, ``q_start`` and ``data`` must be finite, T ≥ 2, ``max_iterations`` ≥ 0.
    """
    q = np.array(q.detach().numpy() if isinstance(q, torch.Tensor) else q, dtype=np.float64)
    q_start = np.asarray(q_start.detach().numpy() if isinstance(q_start, torch.Tensor) else q_start, dtype=np.float64)
    if q.ndim != 3 or q.shape[2] != robot.dof:
        raise ValueError(f"q must have shape [B, T, {robot.dof}], got {list(q.shape)}")
    bsz, knots, dof = q.shape
    if knots < 2:
        raise ValueError(f"q needs at least T = 2 knots, as the layer does, got T = {knots}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, numbers.Integral) or max_iterations < 0:
        raise ValueError(f"max_iterations must be a whole number ≥ 0, got {max_iterations!r}")
    if isinstance(tolerance, bool) or not isinstance(tolerance, numbers.Real) or not 0 <= tolerance < 1:
        raise ValueError(f"tolerance must be a number in [0, 1), got {tolerance!r}")
    if q_start.shape == (bsz, dof):
        q_start = np.repeat(q_start[:, None], 2, axis=1)
    if q_start.shape != (bsz, 2, dof):
        raise ValueError(f"q_start must have shape [{bsz}, {dof}] or [{bsz}, 2, {dof}], got {list(q_start.shape)}")
    terms = list(residuals) if residuals is not None else default_residuals()
    names = [t.name for t in terms]
    weights = dict(weights or {})
    unknown = sorted(set(weights) - set(names))
    if unknown:
        raise ValueError(f"weights for unknown terms {unknown}; the terms are {names}")
    w = np.array([[float(weights.get(n, PAPER_DYNAMICS_WEIGHTS.get(n, 1.0))) for n in names]] * bsz)
    if (w < 0).any() or not np.isfinite(w).all():
        raise ValueError(f"weights must be finite and non-negative, got {dict(zip(names, w[0]))}")
    if any(not gives_gradient(t) for t in terms) and task_loss is None:
        raise ValueError("curvature-only terms stand for a part of task_loss, but no task_loss was given")
    arrays = {k: np.asarray(v.detach().numpy() if isinstance(v, torch.Tensor) else v, dtype=np.float64)
              for k, v in (data or {}).items()}
    for name, array in (("q", q), ("q_start", q_start), *((f"data[{k!r}]", v) for k, v in arrays.items())):
        if not np.isfinite(array).all():
            raise ValueError(f"{name} must be finite; it holds NaN or infinity")
    spec = Backward(robot, dt, terms, 0.0, "none", True, None, None)  # dt checked there

    def evaluate(x: np.ndarray, need_gradient: bool) -> tuple[np.ndarray, np.ndarray | None, list[np.ndarray]]:
        ctx = spec.context(x, q_start, arrays)
        res = spec.residuals(ctx)
        value = spec.own_loss(res, w)
        grad = None
        if task_loss is not None:
            xt = torch.tensor(x, requires_grad=need_gradient)
            with torch.set_grad_enabled(need_gradient):
                lt = task_loss(xt)
            if lt.shape != (bsz,):
                raise ValueError(f"task_loss must return one loss per sample ([{bsz}]), got {list(lt.shape)}")
            value = value + lt.detach().numpy()
            if need_gradient:
                grad = torch.autograd.grad(lt.sum(), xt)[0].numpy().reshape(bsz, -1)
        return value, grad, res

    t0 = time.perf_counter()
    radius_b = np.full(bsz, float(radius) * np.sqrt(knots))
    pairs: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in range(bsz)]
    f, g_task, res = evaluate(q, True)
    initial = f.copy()
    iterations = np.zeros(bsz, dtype=int)
    converged = np.zeros(bsz, dtype=bool)
    history = [f.copy()]
    for _ in range(max_iterations):
        if converged.all():
            break
        ctx = spec.context(q, q_start, arrays)
        dyn, _, ab, _ = spec.assemble(ctx, res, w)
        grad = dyn.reshape(bsz, -1) + (0.0 if g_task is None else g_task)
        low_rank = [low_rank_curvature(p) for p in pairs]
        steps = trust_region_steps(ab, grad, radius_b, low_rank=low_rank)
        s = steps.steps
        predicted = np.einsum("bn,bn->b", grad, s) - 0.5 * steps.curvature
        candidate = q - s.reshape(q.shape)
        f_new, g_new, res_new = evaluate(candidate, True)
        rho = np.where(predicted > 0, (f - f_new) / np.where(predicted > 0, predicted, 1.0), -1.0)
        accept = (f_new < f) & ~converged & np.isfinite(f_new)
        norm_s = np.linalg.norm(s, axis=1)
        radius_b = next_radius(radius_b, rho, norm_s, steps.bounded, floor=1e-14 * np.sqrt(knots), ceiling=np.inf)
        radius_b = np.maximum(radius_b, 1e-14 * np.sqrt(knots))
        for b in np.flatnonzero(accept):
            if g_task is not None and memory:
                d, y = -s[b], g_new[b] - g_task[b]
                if float(d @ y) > 1e-12 * np.linalg.norm(d) * np.linalg.norm(y):
                    pairs[b] = (pairs[b] + [(d, y)])[-memory:]
            # a small decrease means convergence only for a step inside the region (the model's own minimum): a step
            # the radius cuts short is still on its way (a far target: f ~ 1e15 falls by a tiny fraction per step)
            converged[b] = (f[b] - f_new[b]) <= tolerance * max(abs(f[b]), 1e-300) and not steps.bounded[b]
        converged |= ~accept & (radius_b <= 1e-12 * np.sqrt(knots))
        iterations += accept
        keep = accept[:, None, None]
        q = np.where(keep, candidate, q)
        f = np.where(accept, f_new, f)
        if g_task is not None:
            g_task = np.where(accept[:, None], g_new, g_task)
        res = [np.where(keep, rn, r) for r, rn in zip(res, res_new)]
        history.append(f.copy())
    return Solution(q, f, initial, iterations, converged, time.perf_counter() - t0, history)

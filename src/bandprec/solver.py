"""Per-instance trajectory optimization on the layer's machinery: no network, one trajectory per sample.

:func:`solve` minimizes, for each sample b independently,

    f_b(q) = Σ_k w_k L_k(q) + task_loss(q)_b

over the free knots q_1..q_T with the start fixed, subject to the robot's limits as constraints
g(q) ≤ 0 (:mod:`bandprec.residuals.constraints`: torque, velocity and joint position, by default): L_k
are residual terms (the effort of eq. 7 by default, and any task terms in residual form, e.g.
:class:`bandprec.FramePosition`), and ``task_loss`` is any torch function of the trajectory.

The constraints enter through an augmented Lagrangian: for multipliers λ ≥ 0 and penalties μ, the
inner problem f_b + ψ_b(q; λ, μ) is minimized by trust-region Gauss–Newton iterations, and where it
is stationary but a limit is still exceeded by more than ``feasibility`` (relative to the limit), the
multipliers take the step λ ← max(0, λ + μg) (per knot and limit) and μ grows tenfold where the
excess did not fall to a quarter (Nocedal & Wright, *Numerical Optimization*, 2nd ed., Alg. 17.4).
The paper's penalties (eqs. 9, 10) stay selectable: ``residuals=default_residuals(), constraints=()``.

Each iteration is a trust-region
Gauss–Newton step: H of all residual terms (eq. 14, banded), plus the curvature of
``task_loss`` learned from secant pairs of its gradient (:mod:`bandprec.layer.step_memory`), solved by
:func:`bandprec.linalg.trust_region.trust_region_steps`; the step is accepted where the true loss
falls, and each sample's radius follows the ratio of actual to predicted decrease.
"""

from __future__ import annotations

import numbers
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from bandprec.errors import ConvergenceWarning
from bandprec.layer.backward import Backward, gives_gradient, weighted_loss
from bandprec.layer.step_memory import low_rank_curvature, next_radius
from bandprec.linalg.trust_region import trust_region_steps
from bandprec.model.robot import Robot
from bandprec.residuals.base import Residual, ResidualContext
from bandprec.residuals.constraints import (
    Bound,
    PositionBound,
    TorqueBound,
    VelocityBound,
    default_bounds,
    model_key,
    next_shift,
    shift_key,
)
from bandprec.residuals.dynamics_terms import PAPER_DYNAMICS_WEIGHTS, TorqueEffort

__all__ = ["PENALTY", "REASONS", "Solution", "limit_ratios", "solve"]

#: The initial penalty μ of each constraint family (a weight like the terms'; ``weights`` may set it).
PENALTY = 100.0
#: μ grows by this factor where an outer step did not cut the excess to a quarter; past PENALTY_MAX an
#: instance is called infeasible.
PENALTY_GROWTH, PENALTY_MAX = 10.0, 1e12
#: The relative decrease that ends an inner solve while a limit is still exceeded (the multipliers move
#: next); once feasible, the inner solve goes on down to ``tolerance``.
INNER_TOLERANCE = 1e-3
#: A step this small (radians per knot, root mean square) that gains less than the tolerance ends the solve
#: although the trust radius bounded it: near a kink of the active set the radius keeps the steps that small.
SMALL_STEP = 1e-4
#: Iterations without an accepted step after which an instance that ran out of iterations is "stalled".
STALL = 10
#: How often a step is solved again with the active set it predicts (:func:`solve`'s model step).
ACTIVE_SET_ROUNDS = 2
#: Why a solve ended, per instance (:attr:`Solution.reason`).
REASONS = ("converged", "infeasible", "stalled", "iteration limit")


@dataclass
class Solution:
    """What :func:`solve` returns: the optimized trajectories and how the optimization went, per sample b.

    Attributes:
        q: ``[B, T, D]`` float64, the optimized free knots q_1..q_T (the start stays as given).
        loss: ``[B]``, the final objective f_b = Σ_k w_k L_k + task_loss (module docstring) at ``q``, without the
            constraints' terms.
        initial_loss: ``[B]``, f_b at the initial guess; ``initial_loss - loss`` is what the solve gained (when
            the initial guess breaks a limit, the solve may have to give some of the objective up).
        iterations: ``[B]`` int, the accepted trust-region steps of each sample (rejected ones not counted).
        converged: ``[B]`` bool: a stationary point of the inner problem (a step inside the trust region, or a
            tiny one, :data:`SMALL_STEP`, lowered it by less than ``tolerance`` relative to it, or no step is
            accepted down to a vanishing radius)
            that keeps every constraint to ``feasibility``. A stationary point is a local minimum: it may
            still hold a large loss, as for a target out of reach that the arm points at.
        reason: ``[B]`` str, one of :data:`REASONS`: "converged"; "infeasible" (the penalty grew past
            PENALTY_MAX and a limit is still exceeded: no trajectory from this start keeps it, or none that the
            local solve finds); "stalled" (out of iterations, and no step accepted in the last ones);
            "iteration limit" (out of iterations while still making progress).
        violation: ``[B]``, the largest excess over a constraint, relative to its limit (max over knots and
            joints of max(0, g)); 0 where every constraint holds, and without constraints.
        limit_ratios: ``{"torque", "velocity", "position"}`` → ``[B]``: max_t,j |τ|/τ*, |v|/q̇*, |q − c|/h (the
            distance from the centre of the joint's range relative to its half-width): > 1 over the robot's limit.
        multipliers: bound name → ``[B, T+1, D]``, the final λ (0 where a limit is inactive).
        penalties: bound name → ``[B]``, the final μ.
        seconds: the wall time of the whole solve (all samples together), in seconds.
        history: f (``[B]``) at the initial guess and after every iteration (``history[0]`` is ``initial_loss``,
            ``history[-1]`` is ``loss``); a rejected step repeats the previous value.
    """

    q: np.ndarray  #: [B, T, D] the optimized free knots
    loss: np.ndarray  #: [B] the final f_b
    initial_loss: np.ndarray  #: [B] f_b at the initial guess
    iterations: np.ndarray  #: [B] accepted steps
    converged: np.ndarray  #: [B] bool: stationary and feasible
    seconds: float  #: wall time of the whole solve
    history: list[np.ndarray] = field(default_factory=list)  #: f after every iteration, [B] each
    reason: np.ndarray = field(default_factory=lambda: np.array([], dtype=object))  #: [B] one of REASONS
    violation: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: [B] the largest relative excess
    limit_ratios: dict[str, np.ndarray] = field(default_factory=dict)  #: quantity → [B] largest ratio to the limit
    multipliers: dict[str, np.ndarray] = field(default_factory=dict)  #: bound → [B, T+1, D] λ
    penalties: dict[str, np.ndarray] = field(default_factory=dict)  #: bound → [B] μ


def limit_ratios(ctx: ResidualContext) -> dict[str, np.ndarray]:
    """The largest ratio of torque, velocity and joint position to the robot's limit per sample (> 1: over it)."""
    return {b.quantity: b.ratio(ctx).max(axis=(1, 2)) for b in (TorqueBound(), VelocityBound(), PositionBound())}


def _array(value: np.ndarray | torch.Tensor) -> np.ndarray:
    return np.asarray(value.detach().numpy() if isinstance(value, torch.Tensor) else value, dtype=np.float64)


def solve(
    robot: Robot,
    q: np.ndarray | torch.Tensor,
    q_start: np.ndarray | torch.Tensor,
    *,
    dt: float,
    task_loss: Callable[[torch.Tensor], torch.Tensor] | None = None,
    residuals: Sequence[Residual] | None = None,
    constraints: Sequence[Bound] | None = None,
    weights: Mapping[str, float] | None = None,
    data: Mapping[str, np.ndarray | torch.Tensor] | None = None,
    max_iterations: int = 200,
    tolerance: float = 1e-9,
    feasibility: float = 1e-3,
    radius: float = 0.1,
    memory: int = 8,
) -> Solution:
    """Minimize f_b (module docstring) from the initial guess ``q`` ``[B, T, D]``, keeping the constraints.

    ``q_start``: ``[B, D]`` (at rest) or ``[B, 2, D]``. ``residuals``: the residual terms (default: the
    effort, eq. 7); ``constraints``: the limits (default: :func:`bandprec.residuals.constraints.default_bounds`,
    the robot's torque, velocity and position limits; ``()``: none, e.g. with the paper's penalty terms
    ``residuals=bandprec.default_residuals()``). ``weights``: one per term name (default 1, 1, 5 for the
    paper's terms, 1 for others), or per bound name its initial penalty μ (default :data:`PENALTY`);
    curvature-only terms (``gradient=False``) add curvature for a part of ``task_loss`` and are weighted
    like it. ``task_loss(q)`` maps a float64 tensor ``[B, T, D]`` to ``[B]``. ``data``: per-sample data of
    task terms. ``radius``: the initial trust radius in radians per knot; ``memory``: secant pairs kept
    for the curvature of ``task_loss``. ``tolerance``: the relative decrease of a step inside the trust
    region that counts as stationary; ``feasibility``: the excess over a limit, relative to it, that
    counts as keeping it. An instance that has not converged when ``max_iterations`` runs out, or that
    is infeasible, is named in a :class:`bandprec.errors.ConvergenceWarning` and in
    :attr:`Solution.reason`. ``q``, ``q_start`` and ``data`` must be finite, T ≥ 2, ``max_iterations`` ≥ 0.
    """
    q = np.array(_array(q))
    q_start = _array(q_start)
    if q.ndim != 3 or q.shape[2] != robot.dof:
        raise ValueError(f"q must have shape [B, T, {robot.dof}], got {list(q.shape)}")
    bsz, knots, dof = q.shape
    if knots < 2:
        raise ValueError(f"q needs at least T = 2 knots, as the layer does, got T = {knots}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, numbers.Integral) or max_iterations < 0:
        raise ValueError(f"max_iterations must be a whole number ≥ 0, got {max_iterations!r}")
    if isinstance(tolerance, bool) or not isinstance(tolerance, numbers.Real) or not 0 <= tolerance < 1:
        raise ValueError(f"tolerance must be a number in [0, 1), got {tolerance!r}")
    if isinstance(feasibility, bool) or not isinstance(feasibility, numbers.Real) or not 0 < feasibility < 1:
        raise ValueError(f"feasibility must be a number in (0, 1) (an excess relative to the limit), got {feasibility!r}")
    if q_start.shape == (bsz, dof):
        q_start = np.repeat(q_start[:, None], 2, axis=1)
    if q_start.shape != (bsz, 2, dof):
        raise ValueError(f"q_start must have shape [{bsz}, {dof}] or [{bsz}, 2, {dof}], got {list(q_start.shape)}")
    terms = list(residuals) if residuals is not None else [TorqueEffort()]
    bounds = list(constraints) if constraints is not None else default_bounds()
    for b in bounds:
        if not isinstance(b, Bound):
            raise ValueError(f"constraints must be bandprec.residuals.constraints.Bound objects, got {b!r}")
    names, bound_names = [t.name for t in terms], [b.name for b in bounds]
    weights = dict(weights or {})
    unknown = sorted(set(weights) - set(names) - set(bound_names))
    if unknown:
        raise ValueError(f"weights for unknown terms {unknown}; the terms are {names}, the constraints {bound_names}")
    defaults = {**PAPER_DYNAMICS_WEIGHTS, **dict.fromkeys(bound_names, PENALTY)}
    w = np.array([[float(weights.get(n, defaults.get(n, 1.0))) for n in names + bound_names]] * bsz)
    if (w < 0).any() or not np.isfinite(w).all() or (w[:, len(names):] <= 0).any():
        given = dict(zip(names + bound_names, w[0]))
        raise ValueError(f"weights must be finite and non-negative (penalties positive), got {given}")
    if any(not gives_gradient(t) for t in terms) and task_loss is None:
        raise ValueError("curvature-only terms stand for a part of task_loss, but no task_loss was given")
    arrays = {k: _array(v) for k, v in (data or {}).items()}
    for name, array in (("q", q), ("q_start", q_start), *((f"data[{k!r}]", v) for k, v in arrays.items())):
        if not np.isfinite(array).all():
            raise ValueError(f"{name} must be finite; it holds NaN or infinity")
    spec = Backward(robot, dt, terms + bounds, 0.0, "none", True, None, None)  # dt checked there; names unique
    n_terms = len(terms)
    shifts = {n: np.zeros((bsz, knots + 1, dof)) for n in bound_names}

    def context(x: np.ndarray) -> ResidualContext:
        return spec.context(x, q_start, {**arrays, **{shift_key(n): s for n, s in shifts.items()}})

    def excess(ctx: ResidualContext) -> tuple[list[np.ndarray], np.ndarray]:
        """Every bound's g, and the largest excess max(0, g) per sample ``[B]``."""
        g = [b.constraint(ctx) for b in bounds]
        worst = np.max([np.maximum(gi, 0.0).max(axis=(1, 2)) for gi in g], axis=0) if g else np.zeros(bsz)
        return g, worst

    def evaluate(x: np.ndarray, need_gradient: bool) -> tuple[np.ndarray, np.ndarray, Any, list[np.ndarray], np.ndarray]:
        """The inner problem's value (with the constraints' terms), the objective, the task gradient, the residuals
        and the largest excess over a limit."""
        ctx = context(x)
        res = spec.residuals(ctx)
        value = spec.own_loss(res, w)
        augmented = weighted_loss(res[n_terms:], w[:, n_terms:]) if bounds else 0.0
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
        return value, value - augmented, grad, res, excess(ctx)[1]

    def model_step(ctx: ResidualContext, res: list[np.ndarray], low_rank: list, radius_b: np.ndarray) -> tuple:
        """The trust-region step of the Gauss–Newton model, its gradient and predicted decrease. Where the step
        changes which rows of a bound are active, the model takes the predicted active set (the quadratic piece
        beyond each kink, linearized at q) and the step is solved again, up to ACTIVE_SET_ROUNDS times: a
        semismooth Newton step, which the model of the current active set alone cannot foresee."""
        g = [b.constraint(ctx) for b in bounds]
        masks = {b.name: b.active_rows(ctx, gi) for b, gi in zip(bounds, g)}
        for round_ in range(ACTIVE_SET_ROUNDS + 1):
            if round_ == 0:
                mctx, mres = ctx, res
            else:
                mctx = spec.context(ctx.q, q_start, {**ctx.data, **{model_key(n): m for n, m in masks.items()}})
                mctx._cache = dict(ctx._cache)
                mres = spec.residuals(mctx)
            dyn, _, ab, _ = spec.assemble(mctx, mres, w)
            grad = dyn.reshape(bsz, -1) + (0.0 if g_task is None else g_task)
            steps = trust_region_steps(ab, grad, radius_b, low_rank=low_rank)
            # the model's value at q differs from f where its active set does: f(q) − m(s) = m(0) − m(s) − offset
            offset = weighted_loss(mres[n_terms:], w[:, n_terms:]) - weighted_loss(res[n_terms:], w[:, n_terms:])
            predicted = np.einsum("bn,bn->b", grad, steps.steps) - 0.5 * steps.curvature - offset
            if not bounds or round_ == ACTIVE_SET_ROUNDS:
                break
            step = -steps.steps.reshape(ctx.q.shape)
            ahead = {b.name: np.isfinite(gi) & (gi + b.shift(ctx) + b.change(ctx, step) > 0.0) for b, gi in zip(bounds, g)}
            if all(np.array_equal(ahead[n], masks[n]) for n in masks):
                break
            masks = ahead
        return grad, steps, predicted

    t0 = time.perf_counter()
    radius_b = np.full(bsz, float(radius) * np.sqrt(knots))
    pairs: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in range(bsz)]
    f, objective, g_task, res, worst = evaluate(q, True)
    initial = objective.copy()
    iterations = np.zeros(bsz, dtype=int)
    converged = np.zeros(bsz, dtype=bool)
    infeasible = np.zeros(bsz, dtype=bool)
    last_excess = worst.copy()
    since_accept = np.zeros(bsz, dtype=int)
    history = [objective.copy()]
    floor = 1e-14 * np.sqrt(knots)
    for _ in range(max_iterations):
        done = converged | infeasible
        if done.all():
            break
        ctx = context(q)
        low_rank = [low_rank_curvature(p) for p in pairs]
        grad, steps, predicted = model_step(ctx, res, low_rank, radius_b)
        s = steps.steps
        candidate = q - s.reshape(q.shape)
        f_new, objective_new, g_new, res_new, worst_new = evaluate(candidate, True)
        rho = np.where(predicted > 0, (f - f_new) / np.where(predicted > 0, predicted, 1.0), -1.0)
        accept = (f_new < f) & ~done & np.isfinite(f_new)
        norm_s = np.linalg.norm(s, axis=1)
        radius_b = np.maximum(next_radius(radius_b, rho, norm_s, steps.bounded, floor=floor, ceiling=np.inf), floor)
        # a small decrease means a stationary point only for a step inside the region (the model's own minimum): a
        # step the radius cuts short is still on its way (a far target: f ~ 1e15 falls by a tiny fraction per step)
        # while a limit is exceeded, an inner solve ends early (the multipliers move next)
        # (any accepted step that gains less than INNER_TOLERANCE, bounded or not: the multipliers then do the work)
        outside = np.where(accept, worst_new, worst) > feasibility
        relative = np.where(outside, max(tolerance, INNER_TOLERANCE), tolerance)
        # (a bounded step counts too once it is tiny, SMALL_STEP radians per knot: the radius, not the loss, bounds it)
        small = norm_s <= SMALL_STEP * np.sqrt(knots)
        stationary = accept & ((f - f_new) <= relative * np.maximum(np.abs(f), 1e-300)) & (~steps.bounded | outside | small)
        stationary |= ~accept & ~done & (radius_b <= 1e-12 * np.sqrt(knots))
        for b in np.flatnonzero(accept):
            if g_task is not None and memory:
                d, y = -s[b], g_new[b] - g_task[b]
                if float(d @ y) > 1e-12 * np.linalg.norm(d) * np.linalg.norm(y):
                    pairs[b] = (pairs[b] + [(d, y)])[-memory:]
        iterations += accept
        since_accept = np.where(accept, 0, since_accept + 1)
        keep = accept[:, None, None]
        q = np.where(keep, candidate, q)
        f = np.where(accept, f_new, f)
        objective = np.where(accept, objective_new, objective)
        worst = np.where(accept, worst_new, worst)
        if g_task is not None:
            g_task = np.where(accept[:, None], g_new, g_task)
        res = [np.where(keep, rn, r) for r, rn in zip(res, res_new)]
        if stationary.any():
            g = excess(context(q))[0]
            moved = np.zeros(bsz, dtype=bool)
            for b in np.flatnonzero(stationary):
                if worst[b] <= feasibility:  # stationary to the tolerance (relative above) and feasible
                    converged[b] = True
                    continue
                # the multiplier step λ ← max(0, λ + μg) per bound; μ grows where the excess did not fall enough
                grow = worst[b] > 0.25 * last_excess[b]
                for k, (name, gk) in enumerate(zip(bound_names, g)):
                    sigma = next_shift(np.where(np.isfinite(gk[b]), gk[b], -np.inf), shifts[name][b])
                    if grow:
                        sigma = sigma / PENALTY_GROWTH
                        w[b, n_terms + k] *= PENALTY_GROWTH
                    shifts[name][b] = sigma
                last_excess[b] = worst[b]
                moved[b] = True
                infeasible[b] = bool((w[b, n_terms:] > PENALTY_MAX).any())
            if moved.any():  # the inner problem changed: its value and residuals at q
                f_moved, _, _, res_moved, _ = evaluate(q, False)
                f = np.where(moved, f_moved, f)
                res = [np.where(moved[:, None, None], rm, r) for r, rm in zip(res, res_moved)]
        history.append(objective.copy())
    seconds = time.perf_counter() - t0
    final = context(q)
    reason = np.where(converged, "converged", np.where(infeasible, "infeasible", np.where(
        since_accept >= STALL, "stalled", "iteration limit"))).astype(object)
    if max_iterations and not converged.all():
        counts = ", ".join(f"{(reason == r).sum()} {r}" for r in REASONS[1:] if (reason == r).any())
        warnings.warn(
            f"bandprec.solve: {int((~converged).sum())} of {bsz} instances did not converge ({counts}; "
            f"largest excess over a limit {worst.max():.3g} of it): see Solution.reason",
            ConvergenceWarning, stacklevel=2,
        )
    return Solution(
        q, objective, initial, iterations, converged, seconds, history, reason, worst, limit_ratios(final),
        {n: w[:, n_terms + k, None, None] * shifts[n] for k, n in enumerate(bound_names)},
        {n: w[:, n_terms + k].copy() for k, n in enumerate(bound_names)},
    )

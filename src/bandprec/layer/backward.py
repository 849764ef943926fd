"""The preconditioned backward of one batch (eqs. 13–15): linearize, assemble H, take the step.

:class:`Backward` holds everything the backward needs besides the batch, and is picklable
so that helper processes can run it (:mod:`bandprec.layer.workers`). A :class:`Job` is one batch's
backward inputs; :meth:`Backward.run` returns its :class:`Result`.

For sample b the step is s_b = (H_b + λ_b I)⁻¹ g_b, g_b = Σ_k w_k,b ∇L_k,b + g_task,b (eq. 15,
with its typo corrected: the whole gradient is preconditioned) and H_b = Σ_k w_k,b J_kᵀJ_k
(eq. 14). λ_b is the fixed damping, or, with a :class:`~bandprec.TrustRegion`, the smallest
damping that keeps ‖s_b‖ inside the sample's radius (:mod:`bandprec.linalg.trust_region`), after a
check of the step against the dynamic loss at q − s (:meth:`Backward.sane_steps`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any, Literal, NamedTuple

import numpy as np

from bandprec.linalg import band
from bandprec.linalg.trust_region import Steps, TrustRegion, trust_region_steps
from bandprec.model.robot import Robot
from bandprec.residuals import stencil
from bandprec.residuals.base import Residual, ResidualContext, RowScaled

__all__ = ["DT_MAX", "DT_MIN", "Backward", "Job", "Result", "StartGradient", "check_dt", "gives_gradient", "weighted_loss"]

#: What the start knots q_{-1}, q_0 receive from the block: nothing (as the original
#: op), or the exact, unpreconditioned gradient of the weighted dynamic loss.
StartGradient = Literal["none", "exact"]

#: How often a step that leaves its model is solved again (:meth:`Backward.sane_steps`).
RETRIES = 6
#: The smallest failure of the model the check acts on, relative to the weighted dynamic loss.
MISMATCH = 0.01
#: The range of the knot spacing Δt in seconds: 1 µs to 1000 s. Far beyond any robot's control rate
#: either way, and far inside float64: accelerations scale with 1/Δt², a jerk term's with 1/Δt³, and the
#: Gauss–Newton matrix with their squares (up to 1e36 of the joint motion's scale at DT_MIN).
DT_MIN, DT_MAX = 1e-6, 1e3


def check_dt(dt: object) -> float:
    """``dt`` as a float, checked to be a number of seconds in [:data:`DT_MIN`, :data:`DT_MAX`]; else ValueError."""
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.integer, np.floating)) or not DT_MIN <= dt <= DT_MAX:
        raise ValueError(f"dt must be a positive number of seconds in [{DT_MIN:g}, {DT_MAX:g}], got {dt!r}")
    return float(dt)


class Job(NamedTuple):
    """One batch's backward inputs (arrays ``[B, ...]``; ``radius``, ``low_rank`` with the trust region)."""

    q: np.ndarray  #: [B, T, D]
    q_start: np.ndarray  #: [B, 2, D]
    weights: np.ndarray  #: [B, K]: the upstream gradients of the K losses
    task: np.ndarray  #: [B, T, D]: the gradient reaching q_out
    want_start: bool
    data: Mapping[str, np.ndarray]  #: per-sample task data for the residual terms (``ResidualContext.data``)
    radius: np.ndarray | None = None  #: [B]: the trust radius of each step
    low_rank: list[np.ndarray | None] | None = None  #: U_b ``[N, r]`` per sample: curvature added to H_b
    taken: np.ndarray | None = None  #: [B] bool: the optimizer is known to take the steps as they are

    def share(self, samples: slice) -> Job:
        """The job of a contiguous share of the batch."""
        def cut(x: Any) -> Any:
            return None if x is None else x[samples]

        return Job(
            self.q[samples], self.q_start[samples], self.weights[samples], self.task[samples], self.want_start,
            {k: v[samples] for k, v in self.data.items()}, cut(self.radius), cut(self.low_rank), cut(self.taken),
        )


class Result(NamedTuple):
    """One backward's results: the gradients, and with the trust region the steps, g_bᵀs_b and radii."""

    grad: np.ndarray  #: [B, T, D]: the preconditioned gradient of q
    grad_start: np.ndarray | None  #: [B, 2, D] with the exact start gradient
    steps: Steps | None = None
    gradient_dot_step: np.ndarray | None = None  #: [B]
    radius: np.ndarray | None = None  #: [B]: the radius each step was finally solved with

    @staticmethod
    def concatenate(parts: Sequence[Result]) -> Result:
        """The result of a batch from the results of its shares, in order."""

        def cat(values: list[Any]) -> Any:
            if values[0] is None:
                return None
            if isinstance(values[0], Steps):
                return Steps(*(np.concatenate([getattr(v, f.name) for v in values]) for f in dataclasses.fields(Steps)))
            return np.concatenate(values)

        return Result(*(cat([getattr(p, f) for p in parts]) for f in Result._fields))


def weighted_loss(residuals: list[np.ndarray], weights: np.ndarray) -> np.ndarray:
    """Σ_k w_k,b ½ Σ_t ‖r_k,t‖² per sample ``[B]``: the weighted dynamic loss (eq. 11), with the
    loss that each curvature-only term stands for."""
    return sum(weights[:, k] * 0.5 * np.einsum("btm,btm->b", r, r) for k, r in enumerate(residuals))


def gives_gradient(term: Residual) -> bool:
    """Whether a term's gradient enters the step (false for curvature-only terms, ``term.gradient = False``)."""
    return bool(getattr(term, "gradient", True))


class Backward:
    """Everything the backward needs besides the batch (module docstring)."""

    def __init__(
        self,
        robot: Robot,
        dt: float,
        terms: Sequence[Residual],
        damping: float,
        start_gradient: StartGradient,
        precondition: bool,
        threads: int | None,
        trust_region: TrustRegion | None,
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
        self.robot, self.dt, self.terms, self.names = robot, check_dt(dt), list(terms), names
        self.damping, self.start_gradient, self.precondition, self.threads = damping, start_gradient, precondition, threads
        self.trust_region = trust_region

    def context(self, q: np.ndarray, q_start: np.ndarray, data: Mapping[str, np.ndarray] | None = None) -> ResidualContext:
        return ResidualContext(self.robot, self.dt, q, q_start, threads=self.threads, data=data)

    def residuals(self, ctx: ResidualContext) -> list[np.ndarray]:
        """Every term's residual ``[B, T+1, m]``, checked."""
        out = []
        for t in self.terms:
            r = np.asarray(t.residual(ctx), dtype=np.float64)
            if r.ndim != 3 or r.shape[:2] != (ctx.batch, ctx.knots):
                raise ValueError(f"residual {t.name!r} returned shape {r.shape}, expected [B, T+1, m]")
            out.append(r)
        return out

    def losses(self, residuals: list[np.ndarray]) -> list[np.ndarray]:
        """The loss outputs ½ Σ_t ‖r_t‖² ``[B]``; 0 for curvature-only terms (they only carry a weight)."""
        return [
            0.5 * np.einsum("btm,btm->b", r, r) if gives_gradient(t) else np.zeros(r.shape[0])
            for t, r in zip(self.terms, residuals)
        ]

    def own_loss(self, residuals: list[np.ndarray], weights: np.ndarray) -> np.ndarray:
        """The weighted loss of the terms that give a gradient ``[B]`` (curvature-only terms' losses are the
        task loss's, counted there)."""
        own = [k for k, t in enumerate(self.terms) if gives_gradient(t)]
        return weighted_loss([residuals[k] for k in own], weights[:, own])

    @staticmethod
    def jacobian(term: Residual, ctx: ResidualContext, rows: int) -> RowScaled:
        """A term's Jacobian as a :class:`RowScaled` (a plain array has unit row scales), its shape checked.

        ``rows``: m, the size of the term's residual r_t. The base must be ``[B, T+1, m, S, D]`` (S the
        term's offsets), its first two axes possibly 1 (the same for every sample, every knot); the
        scale of a :class:`RowScaled` ``[B, T+1, m]``, any axis possibly 1. Anything else (a missing
        axis, m given as 1) would broadcast into a wrong gradient, and raises ValueError.
        """
        jac = term.jacobian(ctx)
        if isinstance(jac, RowScaled):
            base, scale = np.asarray(jac.base, dtype=np.float64), np.asarray(jac.scale, dtype=np.float64)
        else:
            base = np.asarray(jac, dtype=np.float64)
            scale = None
        lead = (ctx.batch, ctx.knots)
        expected = [*lead, rows, len(term.offsets), ctx.robot.dof]
        if base.ndim != 5 or tuple(base.shape[2:]) != tuple(expected[2:]) or any(
            n not in (1, want) for n, want in zip(base.shape[:2], lead)
        ):
            raise ValueError(
                f"residual {term.name!r} returned a Jacobian of shape {base.shape}, expected {expected} "
                "(its first two axes may be 1)"
            )
        if scale is None:
            return RowScaled(np.ones(base.shape[:3]), base)
        if scale.ndim != 3 or any(n not in (1, want) for n, want in zip(scale.shape, (*lead, rows))):
            raise ValueError(
                f"residual {term.name!r} returned a RowScaled Jacobian whose scale has shape {scale.shape}, expected "
                f"{[*lead, rows]} (any axis may be 1)"
            )
        return jac if (scale is jac.scale and base is jac.base) else RowScaled(scale, base)

    def linearize(
        self,
        ctx: ResidualContext,
        residuals: list[np.ndarray],
        weights: np.ndarray,
        extra: list[np.ndarray | None] | None = None,
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[int, ...]]]:
        """The weighted linearization, one entry per distinct Jacobian base.

        Each entry is (base ``[B, T+1, m, S, D]``, Gauss–Newton weights Σ w·scale² ``[B, T+1, m]``,
        gradient coefficients Σ w·scale·r of the terms that give a gradient, the same over
        all terms, offsets); ``weights`` is ``[B, K]``. ``extra[k]`` (``[B, T+1, m]`` or None)
        raises term k's squared row scales in the Gauss–Newton weights to at least its values.
        """
        groups: dict[int, list] = {}
        for k, (term, r) in enumerate(zip(self.terms, residuals)):
            jac = self.jacobian(term, ctx, r.shape[2])
            expected = r.shape + (len(term.offsets), ctx.robot.dof)
            w = weights[:, k, None, None]
            entry = groups.setdefault(id(jac.base), [jac.base, 0.0, 0.0, 0.0, tuple(term.offsets), expected])
            if entry[4] != tuple(term.offsets):
                raise ValueError(f"residual {term.name!r} shares a Jacobian base with a term of other offsets")
            curvature = jac.scale**2 if extra is None or extra[k] is None else np.maximum(jac.scale**2, extra[k])
            entry[1] = entry[1] + w * curvature
            coeff = w * jac.scale * r
            entry[3] = entry[3] + coeff
            if gives_gradient(term):
                entry[2] = entry[2] + coeff
        return [
            (np.broadcast_to(base, shape), *(np.broadcast_to(x, shape[:3]) for x in (gn, c, c_all)), offs)
            for base, gn, c, c_all, offs, shape in groups.values()
        ]

    def assemble(
        self,
        ctx: ResidualContext,
        residuals: list[np.ndarray],
        weights: np.ndarray,
        want_start: bool = False,
        extra: list[np.ndarray | None] | None = None,
        gradients: bool = True,
    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray, np.ndarray | None]:
        """The gradient of the weighted dynamic loss ``[B, T, D]`` (from the terms that give one), the
        same over all terms (for the step check), the Gauss–Newton band H (eq. 14) and, with the
        exact start gradient, the gradient for q_start ``[B, 2, D]``. ``gradients=False``: H alone
        (the gradients None)."""
        n, d = ctx.q.shape[1], ctx.robot.dof
        with_start = want_start and self.start_gradient == "exact"
        h_stencils, g_stencils, all_stencils = [], [], []
        grad_start = np.zeros(ctx.q_start.shape) if with_start else None
        for base, gn_weight, coeff, coeff_all, offsets in self.linearize(ctx, residuals, weights, extra):
            if not gn_weight.any():  # e.g. a limit term with no active limit: adds nothing to H or g
                continue
            free, start_jac = stencil.fold_boundary(base, offsets, start=with_start)
            first = offsets[0] - 1  # slot s of row t is free knot t + offsets[0] + s = unknown t + offsets[0] + s - 1
            h_stencils.append((free, gn_weight, first))
            g_stencils.append((free, coeff, first))
            all_stencils.append((free, coeff_all, first))
            if grad_start is not None:
                grad_start += np.einsum("btmsd,btm->bsd", start_jac, coeff)
        dyn = dyn_all = None
        if gradients:
            zero = np.zeros(ctx.q.shape)
            dyn = band.gradient(g_stencils, n, threads=self.threads) if g_stencils else zero
            dyn_all = band.gradient(all_stencils, n, threads=self.threads) if all_stencils else zero
        ab = band.gauss_newton(h_stencils, n, threads=self.threads) if h_stencils else np.zeros((ctx.batch, n * d, 1))
        return dyn, dyn_all, ab, grad_start

    def run(self, job: Job, ctx: ResidualContext | None = None, residuals: list[np.ndarray] | None = None) -> Result:
        """The backward of ``job`` (``ctx`` and ``residuals`` of its q, if computed already)."""
        if ctx is None:
            ctx = self.context(job.q, job.q_start, job.data)
        if residuals is None:
            residuals = self.residuals(ctx)
        dyn, dyn_all, ab, grad_start = self.assemble(ctx, residuals, job.weights, job.want_start)
        grad = dyn + job.task
        if not self.precondition:
            return Result(grad, grad_start)
        bsz, n, d = grad.shape
        flat = grad.reshape(bsz, n * d)
        if self.trust_region is None:
            try:
                return Result(band.solve(ab, flat, damping=self.damping, threads=self.threads).reshape(grad.shape), grad_start)
            except band.NotPositiveDefiniteError as exc:
                raise band.NotPositiveDefiniteError(
                    exc.sample, exc.minor, exc.size, self.why_singular(ctx, job.weights, exc.sample)
                ) from None
        radius = job.radius if job.radius is not None else np.full(bsz, self.trust_region.radius * np.sqrt(n))
        steps, radius = self.sane_steps(ctx, residuals, job, ab, dyn_all.reshape(bsz, n * d), flat, radius)
        return Result(
            steps.steps.reshape(grad.shape), grad_start, steps, np.einsum("bn,bn->b", flat, steps.steps), radius
        )

    def why_singular(self, ctx: ResidualContext, weights: np.ndarray, sample: int) -> str:
        """What made sample ``sample``'s H singular under a fixed damping, for the error message."""
        if not np.any(weights[sample] > 0):
            return (f"every loss weight of this sample is zero and the damping is {self.damping:g}; give a dynamics term "
                    "a positive weight, the layer a positive damping, or use the trust region (the default)")
        ratio = float(np.max(np.abs(ctx.velocity()[sample]) / ctx.robot.max_velocity))
        if ratio > 10.0:
            return (f"its trajectory moves at up to {ratio:.3g} times the velocity limit q̇*, far outside the robot's "
                    "range of motion, where H is singular in float64; the previous step was too large: use the trust "
                    "region (the default) or lower the learning rate")
        return ("H is singular in float64 although the weights are positive (a term without curvature in some "
                "direction); give the layer a positive damping or use the trust region (the default)")

    def __call__(self, job: Job) -> Result:
        """:meth:`run` from scratch (what a helper process calls)."""
        return self.run(job)

    def sane_steps(
        self,
        ctx: ResidualContext,
        residuals: list[np.ndarray],
        job: Job,
        ab: np.ndarray,
        dyn: np.ndarray,
        flat: np.ndarray,
        radius: np.ndarray,
    ) -> tuple[Steps, np.ndarray]:
        """Trust-region steps, each checked against the dynamic loss at q − s.

        H is the Gauss–Newton matrix at q: a limit term inactive there (eqs. 9, 10) adds no
        curvature, so a step can cross deep into a limit unseen. Each step is evaluated. Where
        the weighted dynamic loss at q − s exceeds its model −g_dynᵀs + ½ sᵀHs by more than
        half the step's predicted decrease and more than :data:`MISMATCH` of the loss, the
        step is solved again (at most :data:`RETRIES` times):

        * in training, where a network applies only a fraction of each step, the rows that the
          step wakes (a row scale of a :class:`RowScaled` Jacobian, zero at q and not at q − s)
          get the curvature that makes their model cost equal their cost at q − s
          (½ c u² = ½ r(q − s)², u the row's linear change, c at most the row's active weight;
          the gradient stays exact);
        * where the optimizer is known to take the sample's steps as they are (``job.taken``:
          a per-instance problem), the radius falls to a quarter of the step instead, the
          classical trust-region answer.
        """
        tr = self.trust_region
        assert tr is not None
        weights = job.weights
        low_rank = job.low_rank if job.low_rank is not None else [None] * len(flat)
        taken = job.taken if job.taken is not None else np.zeros(len(flat), dtype=bool)
        steps = trust_region_steps(
            ab, flat, radius, min_damping=self.damping, low_rank=low_rank, tolerance=tr.tolerance, threads=self.threads
        )
        loss_now = weighted_loss(residuals, weights)
        todo = np.arange(len(flat))
        radius = np.array(radius, dtype=np.float64)
        ab = ab.copy()
        extra: list[np.ndarray | None] = [None] * len(residuals)
        for _ in range(RETRIES):
            sub = ctx.subset(todo)
            s = steps.steps[todo]
            step = -s.reshape(sub.q.shape)
            ahead = sub.shifted(step)
            ahead_residuals = self.residuals(ahead)
            actual = weighted_loss(ahead_residuals, weights[todo]) - loss_now[todo]
            s_h_s = np.einsum("bn,bn->b", s, band.matvec(ab[todo], s, threads=self.threads))
            model = -np.einsum("bn,bn->b", dyn[todo], s) + 0.5 * s_h_s
            decrease = np.einsum("bn,bn->b", flat[todo], s) - 0.5 * steps.curvature[todo]
            unmodelled = actual - model
            # the model failed: by half the step's decrease, and by a percent of the dynamic loss (the rounding
            # of a nearly converged step, or the kink of a limit it grazes, is not a failure)
            bad = (unmodelled > 0.5 * np.abs(decrease)) & (unmodelled > MISMATCH * np.abs(loss_now[todo]))
            if not bad.any():
                break
            learn = bad & ~taken[todo]  # where the steps are taken as they are, the radius shrinks instead
            added = False
            for k, term in enumerate(self.terms if learn.any() else ()):
                rows = residuals[k].shape[2]
                now, later = self.jacobian(term, sub, rows), self.jacobian(term, ahead, rows)
                shape = residuals[k][todo].shape
                scale_now, scale_later = np.broadcast_to(now.scale, shape), np.broadcast_to(later.scale, shape)
                woken = (scale_now == 0.0) & (scale_later != 0.0) & learn[:, None, None]
                if not woken.any():
                    continue
                window = stencil.windows(step, np.zeros_like(sub.q_start), tuple(term.offsets))
                u = np.einsum("btmsd,btsd->btm", np.broadcast_to(now.base, shape + window.shape[2:]), window)
                active = np.square(scale_later)  # the row's weight once active: the most it gets
                with np.errstate(divide="ignore", invalid="ignore"):
                    matched = np.where(u != 0.0, np.square(ahead_residuals[k]) / np.square(u), active)
                curvature = np.where(woken, np.minimum(matched, active), 0.0)
                if extra[k] is None:
                    extra[k] = np.zeros(residuals[k].shape)
                extra[k][todo] = np.maximum(extra[k][todo], curvature)
                added = True
            todo = todo[bad]
            if added:  # H changes only where rows got curvature; a shrunk radius alone needs no new H
                sub = ctx.subset(todo)
                _, _, ab[todo], _ = self.assemble(
                    sub, [r[todo] for r in residuals], weights[todo], False, [None if e is None else e[todo] for e in extra],
                    gradients=False,
                )
            shrink = todo[taken[todo]]
            radius[shrink] = 0.25 * np.linalg.norm(steps.steps[shrink], axis=1)
            redo = trust_region_steps(
                ab[todo], flat[todo], radius[todo], min_damping=self.damping, low_rank=[low_rank[i] for i in todo],
                tolerance=tr.tolerance, threads=self.threads,
            )
            for field in dataclasses.fields(Steps):
                getattr(steps, field.name)[todo] = getattr(redo, field.name)
        return steps, radius

"""Residual terms of the dynamic loss, with their Jacobian blocks over a knot window (eqs. 7–11, 13).

A term gives, for every knot t = 0..T, an m-vector r_t and its derivative w.r.t. the
knots t + o, o in ``offsets``. Its loss is ½ Σ_t ‖r_t‖² (eqs. 7, 9, 10). A term knows
its stencil, not the boundary rules (:mod:`bandprec.residuals.stencil`) nor the band layout
(:mod:`bandprec.linalg.band`). Implement :class:`Residual` to add a term of your own; a wider
stencil widens the band of the Gauss–Newton matrix accordingly.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from bandprec.model import dynamics
from bandprec.model.robot import Robot
from bandprec.residuals import stencil

__all__ = ["Residual", "ResidualContext", "RowScaled", "clip", "clip_derivative"]


def clip(x: np.ndarray, c: float) -> np.ndarray:
    """clip(x, c) = max(x - c, 0)/(1 - c) (eq. 8)."""
    return np.maximum(x - c, 0.0) / (1.0 - c)


def clip_derivative(x: np.ndarray, c: float) -> np.ndarray:
    """d clip(x, c)/dx, taken as 0 at the kink x = c."""
    return np.where(x > c, 1.0 / (1.0 - c), 0.0)


class ResidualContext:
    """A batch of trajectories with its boundary knots, and the quantities terms share (cached).

    ``q`` is ``[B, T, D]`` (q_1..q_T), ``q_start`` ``[B, 2, D]`` (q_{-1}, q_0), both float64.
    ``data`` holds per-sample task data for task residual terms (arrays ``[B, ...]``, e.g. a
    target position and a time), as passed to the layer's ``data`` argument.
    """

    def __init__(
        self,
        robot: Robot,
        dt: float,
        q: np.ndarray,
        q_start: np.ndarray,
        *,
        threads: int | None = None,
        data: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        self.robot = robot
        self.dt = float(dt)
        self.q = q
        self.q_start = q_start
        self.threads = threads
        self.data: dict[str, np.ndarray] = dict(data or {})
        self._cache: dict[object, np.ndarray] = {}

    def subset(self, samples: slice | np.ndarray) -> ResidualContext:
        """The context of some of the samples (a slice or indices), keeping what was computed already."""
        sub = ResidualContext(
            self.robot, self.dt, self.q[samples], self.q_start[samples], threads=self.threads,
            data={k: v[samples] for k, v in self.data.items()},
        )
        sub._cache = {  # arrays per sample are cut, shared ones kept; anything else is recomputed
            k: v[samples] if v.shape[0] == self.batch else v for k, v in self._cache.items() if isinstance(v, np.ndarray)
        }
        return sub

    def shifted(self, step: np.ndarray) -> ResidualContext:
        """The context of q + ``step`` (``[B, T, D]``) that keeps this one's Jacobian bases ∂τ/∂q and
        ∂v/∂q: residuals are computed anew, Jacobians are linearized at q with the new rows' scales."""
        ahead = ResidualContext(self.robot, self.dt, self.q + step, self.q_start, threads=self.threads, data=self.data)
        ahead._cache = {k: self._cache[k] for k in ("dtau", "dv") if k in self._cache}
        return ahead

    @property
    def batch(self) -> int:
        return self.q.shape[0]

    @property
    def knots(self) -> int:
        """Number of residual knots, T + 1."""
        return self.q.shape[1] + 1

    def window(self, offsets: tuple[int, ...]) -> np.ndarray:
        """The knots q_{t+o}, ``[B, T+1, S, D]`` (see :func:`bandprec.residuals.stencil.windows`)."""
        key = ("window", tuple(offsets))
        if key not in self._cache:
            self._cache[key] = stencil.windows(self.q, self.q_start, tuple(offsets))
        return self._cache[key]

    def velocity(self) -> np.ndarray:
        """v_t for t = 0..T (v_T = 0), ``[B, T+1, D]`` (eq. 5)."""
        if "v" not in self._cache:
            self._cache["v"] = stencil.velocity(self.window(stencil.DYNAMICS_OFFSETS), self.dt)
        return self._cache["v"]

    def acceleration(self) -> np.ndarray:
        """a_t for t = 0..T, ``[B, T+1, D]`` (eq. 6)."""
        if "a" not in self._cache:
            self._cache["a"] = stencil.acceleration(self.window(stencil.DYNAMICS_OFFSETS), self.dt)
        return self._cache["a"]

    def difference_jacobian(self) -> np.ndarray:
        """∂v_t/∂q_{t+o} for o = 0, 1: ``[1, 1, D, 2, D]`` (constant, eq. 5)."""
        if "dv" not in self._cache:
            eye = np.eye(self.robot.dof) / self.dt
            self._cache["dv"] = np.stack([-eye, eye], axis=1)[None, None]
        return self._cache["dv"]

    def _states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = self.robot.dof
        win = self.window(stencil.DYNAMICS_OFFSETS)
        return (win[:, :, 1].reshape(-1, d), self.velocity().reshape(-1, d), self.acceleration().reshape(-1, d))

    def torque(self) -> np.ndarray:
        """τ_t = RNEA(q_t, v_t, a_t) + armature ⊙ a_t for t = 0..T, ``[B, T+1, D]``."""
        if "tau" not in self._cache:
            tau = dynamics.torque(self.robot, *self._states(), threads=self.threads)
            self._cache["tau"] = tau.reshape(self.batch, self.knots, self.robot.dof)
        return self._cache["tau"]

    def torque_jacobian(self) -> np.ndarray:
        """∂τ_t/∂q_{t+o} for o = -1, 0, 1: ``[B, T+1, D, 3, D]``."""
        if "dtau" not in self._cache:
            b, k, d = self.batch, self.knots, self.robot.dof
            # ∂τ_t/∂q_{t+o} = [o = 0]·∂τ/∂q + c_v[o]/Δt·∂τ/∂v + c_a[o]/Δt²·∂τ/∂a (eqs. 5, 6)
            coef = np.stack(
                [[0.0, 1.0, 0.0], stencil.VELOCITY_COEFFICIENTS / self.dt, stencil.ACCELERATION_COEFFICIENTS / self.dt**2]
            )
            jac = dynamics.torque_jacobian(self.robot, *self._states(), coef, threads=self.threads).reshape(b, k, d, 3, d)
            self._cache["dtau"] = jac
        return self._cache["dtau"]


@dataclass(frozen=True)
class RowScaled:
    """A Jacobian diag(scale)·base whose ``base`` several terms share.

    ``scale`` is ``[B, T+1, m]``; ``base`` is ``[B, T+1, m, S, D]`` (leading axes may be 1
    to broadcast). Terms returning the same ``base`` object are merged in the backward:
    Σ_k w_k J_kᵀJ_k = baseᵀ diag(Σ_k w_k scale_k²) base, so H costs one product per base.
    """

    scale: np.ndarray
    base: np.ndarray

    def dense(self) -> np.ndarray:
        """The Jacobian as a plain ``[B, T+1, m, S, D]`` array."""
        return self.scale[..., None, None] * self.base


@runtime_checkable
class Residual(Protocol):
    """A residual term of the dynamic loss (one block of r in eq. 13).

    ``name``: the key of its loss. ``offsets``: consecutive knot offsets including 0.
    ``residual(ctx)``: ``[B, T+1, m]``. ``jacobian(ctx)``: ``[B, T+1, m, S, D]`` (or a
    :class:`RowScaled` of that shape), the derivative of r_t w.r.t. q_{t + offsets[s]},
    as if every knot were free (the layer applies the boundary rules).
    """

    name: str
    offsets: tuple[int, ...]

    def residual(self, ctx: ResidualContext) -> np.ndarray: ...

    def jacobian(self, ctx: ResidualContext) -> np.ndarray | RowScaled: ...

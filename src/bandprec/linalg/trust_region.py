"""The per-sample trust-region step: the damping λ_b that keeps (A_b + λ_b I)⁻¹ g_b inside a region.

For each sample b the step is s_b = (A_b + λ_b I)⁻¹ g_b, where A_b = H_b + U_b U_bᵀ is the
band Gauss–Newton matrix of the dynamic loss (eq. 14) plus an optional low-rank curvature
U_b U_bᵀ (the task curvature of :mod:`bandprec.layer.step_memory`). H_b alone holds no curvature of the
task loss, so where it is flat and the task gradient is not, the undamped step (eq. 15) is
huge. :func:`trust_region_steps` picks the smallest λ_b ≥ λ_min with ‖s_b‖ ≤ Δ_b by the
Moré–Sorensen iteration: Newton's method on 1/Δ − 1/‖s(λ)‖, one band Cholesky factorization
per iterate (O(T) each; two to four iterates are typical). A low-rank part enters by the
Woodbury identity, so A_b is never formed; it solves through H_b + λI, so it is accurate
where that is well conditioned (condition ≲ 10¹²; one step of iterative refinement follows),
not where H_b is near-singular and only the low-rank part makes A_b definite. Where the step
with λ_min lies inside the region, it is returned as it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg.lapack as lapack

from bandprec._native import kernels
from bandprec.linalg.band import lower_band, matvec

__all__ = ["Steps", "TrustRegion", "trust_region_steps"]


@dataclass(frozen=True)
class TrustRegion:
    """The layer's step control: every sample's step stays inside ‖s_b‖ ≤ radius·√T.

    ``radius`` is in radians per knot: the root mean square over the T knots of the step's
    joint-space norm. ``adaptive``: learn each sample's radius and its task curvature across
    calls where the optimizer moved the sample along its own step (:mod:`bandprec.layer.step_memory`);
    ``memory``: secant pairs kept per sample; ``tolerance``: a bounded step's norm lies within
    [(1 − tolerance), 1] of the radius.
    """

    radius: float = 0.1
    adaptive: bool = True
    memory: int = 6
    tolerance: float = 0.1

    def __post_init__(self) -> None:
        if isinstance(self.radius, bool) or not (isinstance(self.radius, (int, float)) and np.isfinite(self.radius)
                                                  and self.radius > 0):
            raise ValueError(f"the trust radius must be a positive number of radians per knot, got {self.radius!r}")
        if not isinstance(self.adaptive, bool):
            raise TypeError(f"adaptive must be true or false, got {self.adaptive!r}")
        if isinstance(self.memory, bool) or not isinstance(self.memory, int) or self.memory < 0:
            raise ValueError(f"memory must be a non-negative integer (secant pairs per sample), got {self.memory!r}")
        if not (isinstance(self.tolerance, (int, float)) and 0 < self.tolerance < 1):
            raise ValueError(f"tolerance must lie in (0, 1), got {self.tolerance!r}")


@dataclass(frozen=True)
class Steps:
    """What :func:`trust_region_steps` returns, per sample b."""

    steps: np.ndarray  #: [B, N]: s_b = (A_b + λ_b I)⁻¹ g_b
    damping: np.ndarray  #: [B]: λ_b
    curvature: np.ndarray  #: [B]: s_bᵀ A_b s_b, the model's curvature along the step
    bounded: np.ndarray  #: [B] bool: whether the region bounds the step (λ_b > λ_min)


def trust_region_steps(
    ab: np.ndarray,
    rhs: np.ndarray,
    radius: np.ndarray | float,
    *,
    min_damping: float = 0.0,
    low_rank: list[np.ndarray | None] | None = None,
    tolerance: float = 0.1,
    max_iterations: int = 30,
    threads: int | None = None,
) -> Steps:
    """The steps s_b = (A_b + λ_b I)⁻¹ rhs_b with ‖s_b‖ ≤ radius_b (module docstring).

    ``ab`` ``[B, N, u+1]`` is H in band storage (:mod:`bandprec.linalg.band`), ``rhs`` ``[B, N]``,
    ``radius`` a positive number or ``[B]``, ``low_rank`` per sample ``None`` or U_b ``[N, r]``.
    λ_b = ``min_damping`` where that step lies inside the region; otherwise λ_b > ``min_damping``
    with (1 − ``tolerance``)·radius_b ≤ ‖s_b‖ ≤ radius_b. Compiled (:func:`bandprec._native.kernels.band_kernels`):
    the same iteration in C++, ``threads`` threads over the batch; the Python reference is :func:`_step`.
    """
    if ab.ndim != 3 or rhs.shape != ab.shape[:2]:
        raise ValueError(f"ab must be [B, N, u+1] and rhs [B, N], got {ab.shape} and {rhs.shape}")
    bsz, size = rhs.shape
    radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (bsz,))
    if not np.all(np.isfinite(radius) & (radius > 0)):
        raise ValueError(f"the trust radius must be positive and finite, got {radius.tolist()}")
    if not (np.isfinite(min_damping) and min_damping >= 0):
        raise ValueError(f"min_damping must be a non-negative number, got {min_damping!r}")
    if not 0 < tolerance < 1:
        raise ValueError(f"tolerance must lie in (0, 1), got {tolerance!r}")
    for name, arr in (("Gauss-Newton matrix", ab), ("gradient", rhs)):
        bad = ~np.isfinite(arr).reshape(bsz, -1).all(axis=1)
        if bad.any():
            raise ValueError(f"the {name} of batch element {int(np.argmax(bad))} is not finite")
    low_rank = low_rank if low_rank is not None else [None] * bsz
    steps, damping, curvature = np.empty(rhs.shape), np.empty(bsz), np.empty(bsz)
    compiled = kernels.band_kernels()
    if compiled is not None:
        compiled.trust_region_steps(
            ab, rhs, np.ascontiguousarray(radius), float(min_damping), float(tolerance), int(max_iterations),
            list(low_rank), steps, damping, curvature, kernels.threads(threads),
        )
        return Steps(steps, damping, curvature, damping > min_damping)
    for b in range(bsz):
        system = _System(lower_band(ab[b]), low_rank[b])
        steps[b], damping[b] = _step(system, rhs[b], float(radius[b]), float(min_damping), tolerance, max_iterations)
        curvature[b] = system.quadratic(steps[b])
    return Steps(steps, damping, curvature, damping > min_damping)


class _System:
    """A = H + UUᵀ for one sample: factor A + λI, solve with it (Woodbury for the low-rank part)."""

    def __init__(self, band: np.ndarray, u: np.ndarray | None) -> None:
        self.band = band
        self.u = None if u is None or u.shape[1] == 0 else np.asarray(u, dtype=np.float64)
        # ‖H‖ ≤ ‖H‖_F (band[0] is the diagonal, band[1:] the entries below it, each twice in H)
        self.norm_bound = float(np.sqrt(np.square(band[0]).sum() + 2.0 * np.square(band[1:]).sum()))
        if self.u is not None:
            self.norm_bound += float(np.square(self.u).sum())  # ‖UUᵀ‖ ≤ ‖U‖_F²
        self._factor: np.ndarray | None = None
        self._damping = 0.0
        self._woodbury: tuple[np.ndarray, np.ndarray] | None = None

    def factor(self, damping: float) -> bool:
        """Factor A + damping·I; false if H + damping·I is not positive definite."""
        shifted = self.band.copy(order="F")
        shifted[0] += damping
        factor, info = lapack.dpbtrf(shifted, lower=1, overwrite_ab=1)
        if info < 0:  # pragma: no cover - an argument error is a bug here
            raise RuntimeError(f"dpbtrf: illegal value in argument {-info}")
        if info > 0:
            return False
        self._factor, self._damping = factor, damping
        if self.u is not None:  # (H + λI + UUᵀ)⁻¹ = K⁻¹ − K⁻¹U (I + UᵀK⁻¹U)⁻¹ UᵀK⁻¹, K = H + λI
            z = self._band_solve(self.u)
            small = np.eye(self.u.shape[1]) + self.u.T @ z
            self._woodbury = (z, np.linalg.cholesky(0.5 * (small + small.T)))
        return True

    def _band_solve(self, rhs: np.ndarray) -> np.ndarray:
        x, info = lapack.dpbtrs(self._factor, rhs, lower=1)
        if info != 0:  # pragma: no cover
            raise RuntimeError(f"dpbtrs: illegal value in argument {-info}")
        return x

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """(A + λI)⁻¹ rhs with the last factored λ (with a low-rank part: Woodbury and one step of
        iterative refinement, which recovers the digits its cancellation loses)."""
        if self._woodbury is None:
            return self._band_solve(rhs)
        x = self._woodbury_solve(rhs)
        return x + self._woodbury_solve(rhs - self._apply(x))

    def _woodbury_solve(self, rhs: np.ndarray) -> np.ndarray:
        z, chol = self._woodbury
        x = self._band_solve(rhs)
        return x - z @ np.linalg.solve(chol.T, np.linalg.solve(chol, self.u.T @ x))

    def _apply(self, x: np.ndarray) -> np.ndarray:
        """(H + λI + UUᵀ) x with the last factored λ."""
        return matvec(self.band.T[None], x[None])[0] + self._damping * x + self.u @ (self.u.T @ x)

    def quadratic(self, s: np.ndarray) -> float:
        """sᵀ A s (without any damping)."""
        value = float(s @ matvec(self.band.T[None], s[None])[0])
        if self.u is not None:
            value += float(np.square(self.u.T @ s).sum())
        return value


def _step(
    system: _System, g: np.ndarray, radius: float, lam_min: float, tolerance: float, max_iterations: int
) -> tuple[np.ndarray, float]:
    gnorm = float(np.linalg.norm(g))
    if gnorm == 0.0:
        return np.zeros_like(g), lam_min
    target = radius * (1.0 - 0.5 * tolerance)  # aim inside the accepted window [(1 − tol)Δ, Δ]
    # Bounds on the λ with ‖s(λ)‖ = target: ‖s(λ)‖ ≤ ‖g‖/λ and ‖s(λ)‖ ≥ ‖g‖/(λ + ‖A‖).
    hi = max(lam_min, gnorm / target)
    lo = max(lam_min, gnorm / radius - system.norm_bound)
    lam = lam_min
    for _ in range(max_iterations):
        if not system.factor(lam):  # A + λI is not positive definite: λ lies below the answer
            lo = max(lo, lam)
            lam = _between(lo, hi)
            continue
        s = system.solve(g)
        ns = float(np.linalg.norm(s))
        if ns <= radius:
            if lam == lam_min or ns >= (1.0 - tolerance) * radius:
                return s, lam
            hi = min(hi, lam)
        else:
            lo = max(lo, lam)
        # Newton on 1/Δ − 1/‖s(λ)‖: d‖s‖/dλ = −sᵀ(A + λI)⁻¹s / ‖s‖; in NumPy's arithmetic, so that a curvature that
        # underflows to 0 or a step that overflows gives inf or NaN (and a bisection) rather than an exception
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            lam_next = float(lam + np.float64(ns) ** 2 / np.float64(s @ system.solve(s)) * (ns - target) / target)
        lam = lam_next if lo < lam_next < hi else _between(lo, hi)
        if hi - lo <= 1e-12 * hi:
            break
    system.factor(hi)  # ‖s(hi)‖ ≤ ‖g‖/hi ≤ target: inside
    s = system.solve(g)
    ns = float(np.linalg.norm(s))
    return (s * (radius / ns) if ns > radius else s), hi


def _between(lo: float, hi: float) -> float:
    """A point strictly inside (lo, hi), geometric where lo > 0."""
    return float(np.sqrt(lo * hi)) if lo > 0 else 1e-4 * hi

"""Hypothesis strategies for the property tests: the data itself is drawn, so that a failure shrinks.

Arrays use hypothesis' default fill (one background value and a few drawn elements), which keeps large
arrays within hypothesis' budget and shrinks a failure to a few meaningful entries. Matrices that must
be positive definite are so by construction, never by a filter.
"""

from __future__ import annotations

import functools

import numpy as np
from _trajectories import DT, VEL_MAX, D
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp


@functools.cache
def floats(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Finite floats in [lo, hi]."""
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@functools.cache
def arrays(shape, lo: float = -3.0, hi: float = 3.0, elements: st.SearchStrategy[float] | None = None):
    """float64 arrays of ``shape`` with elements in [lo, hi] (±3: the span of a standard normal draw).

    Cached: a composite strategy asks for the same shapes again and again, and each new strategy object
    would be validated anew."""
    return hnp.arrays(np.float64, shape, elements=floats(lo, hi) if elements is None else elements)


def _lower_to_dense(low: np.ndarray) -> np.ndarray:
    """The symmetric dense matrices whose sub-diagonal r holds ``low[:, j, r]`` (r ≥ 1; low [B, N, u + 1])."""
    bsz, size, width = low.shape
    a = np.zeros((bsz, size, size))
    for r in range(1, width):
        j = np.arange(size - r)
        a[:, j + r, j] = low[:, : size - r, r]
    return a + a.transpose(0, 2, 1)


@st.composite
def spd_band(draw, bsz: int, size: int, u: int, entry: float = 3.0, margin: tuple[float, float] = (1.0, 3.0)):
    """Dense [B, N, N] symmetric band matrices of half-bandwidth min(u, N − 1), strictly diagonally dominant
    by a margin in ``margin``: positive definite and well conditioned by construction.

    One array is drawn for the whole batch (column 0 the margins, the rest the sub-diagonals): hypothesis
    draws about √n of an array's n elements itself, so one large array costs less than several."""
    u = min(u, size - 1)
    raw = draw(arrays((bsz, size, u + 1), -1.0, 1.0))
    a = _lower_to_dense(entry * raw)
    lo, hi = margin
    diag = np.abs(a).sum(axis=2) + lo + (hi - lo) * 0.5 * (raw[:, :, 0] + 1.0)
    a[:, np.arange(size), np.arange(size)] = diag
    return a


def away_from_zero(x: np.ndarray, gap: float = 0.5) -> np.ndarray:
    """x moved away from 0 by ``gap`` (its sign kept, 0 to +gap): magnitudes ≥ gap."""
    return np.where(x >= 0.0, x + gap, x - gap)


@st.composite
def banded_factors(draw, bsz: int, rows: int, size: int, half: int, wrap: bool = True):
    """[B, rows, N] Jacobians with entries in ±3 only where |i' − j| ≤ half, i' = i mod N (``wrap``) or i; the
    entries at i' = j are at least 0.5 in magnitude, so that each N-row block, a band matrix, is far from
    zero (the drawn diagonal is moved away from 0 by 0.5)."""
    jac = draw(arrays((bsz, rows, size), -3.0, 3.0))
    i, j = np.indices((rows, size))
    if wrap:
        i = i % size
    jac[:, i == j] = away_from_zero(jac[:, i == j] * (2.5 / 3.0))
    jac[:, np.abs(i - j) > half] = 0.0
    return jac


@st.composite
def ur10_motions(draw, bsz: int, T: int, fast: bool | list[bool]):
    """q [B, T, D] and q_start [B, 2, D] of smooth UR10 motions from anywhere in [−π, π]⁶: a start velocity
    and accelerations are drawn, the velocities integrate them and the knots the velocities.

    The envelope is that of _trajectories.make_trajectory's random walk (accelerations normal with
    σ = 150 rad/s² fast, 0.5 slow): fast starts at up to 1.3 q̇*, accelerations are bounded by 3σ and the
    velocity by the start's bound plus 3σ√T·Δt, the walk's 3σ (so that accelerations of one sign over
    many knots, which hypothesis draws readily, do not leave the envelope); slow starts at up to 1 % of q̇*,
    with accelerations and the velocity bounded by σ, σ√T·Δt, so that every limit stays inactive, also at
    the stop at the end (a_T = −v_{T−1}/Δt). ``fast`` may be one flag per sample. One array is drawn for
    the batch.
    """
    flags = [fast] * bsz if isinstance(fast, bool) else list(fast)
    raw = draw(arrays((bsz, T + 2, D), -1.0, 1.0))
    qs, starts = [], []
    for b, f in enumerate(flags):
        frac, sigma, k = (1.3, 150.0, 3.0) if f else (0.01, 0.5, 1.0)
        v0 = frac * VEL_MAX * raw[b, 1]
        bound = frac * VEL_MAX + k * sigma * np.sqrt(T) * DT
        velocity = np.clip(v0 + DT * np.cumsum(k * sigma * raw[b, 2:], axis=0), -bound, bound)
        q0 = np.pi * raw[b, 0]
        qs.append(q0 + DT * np.cumsum(velocity, axis=0))
        starts.append(np.stack([q0 - v0 * DT, q0]))
    return np.stack(qs), np.stack(starts)

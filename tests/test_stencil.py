"""Tests of the knot windows, the difference quotients (eqs. 5, 6) and the boundary folding (Sec. 3).

The reference is a plain-Python knot lookup with the boundary rules of docs/design.md:
q_s = q_{-1} for s < −1, q_{-1} and q_0 from q_start, q_1..q_T free, q_s = q_T for s > T.
"""

from __future__ import annotations

import numpy as np
import pytest
from _strategies import arrays
from hypothesis import example, given, settings
from hypothesis import strategies as st

from bandprec.residuals import stencil

SETTINGS = settings(max_examples=40, deadline=None)

los = st.integers(-3, 0)
his = st.integers(0, 3)
horizons = st.integers(1, 6)


def knot(q: np.ndarray, q_start: np.ndarray, s: int) -> np.ndarray:
    """q_s ``[B, D]`` by the boundary rules."""
    t_last = q.shape[1]
    if s <= -1:
        return q_start[:, 0]
    if s == 0:
        return q_start[:, 1]
    if s > t_last:
        return q[:, t_last - 1]
    return q[:, s - 1]


def reference_windows(q: np.ndarray, q_start: np.ndarray, offsets: tuple[int, ...]) -> np.ndarray:
    t_last = q.shape[1]
    out = np.empty((q.shape[0], t_last + 1, len(offsets), q.shape[2]))
    for t in range(t_last + 1):
        for si, o in enumerate(offsets):
            out[:, t, si] = knot(q, q_start, t + o)
    return out


@st.composite
def trajectories(draw):
    """(q [B, T, D], q_start [B, 2, D]) of any knots: the windows and the folding are linear in them."""
    bsz, t_last, dof = draw(st.integers(1, 3)), draw(horizons), draw(st.integers(1, 4))
    knots = draw(arrays((bsz, t_last + 2, dof)))  # one array: q_start, then q
    return knots[:, 2:], knots[:, :2]


def fixed_trajectory(bsz: int, t_last: int, dof: int) -> tuple[np.ndarray, np.ndarray]:
    """An @example's trajectory: distinct knots, so that a wrong slot shows."""
    knots = np.arange(bsz * (t_last + 2) * dof, dtype=float).reshape(bsz, t_last + 2, dof) * 0.37 - 1.0
    return knots[:, 2:], knots[:, :2]


@SETTINGS
@given(lo=los, hi=his, traj=trajectories())
@example(lo=-3, hi=3, traj=fixed_trajectory(bsz=2, t_last=1, dof=2))
@example(lo=0, hi=0, traj=fixed_trajectory(bsz=1, t_last=1, dof=1))
def test_windows_match_reference(lo, hi, traj):
    q, q_start = traj
    bsz, t_last, dof = q.shape
    offsets = tuple(range(lo, hi + 1))
    win = stencil.windows(q, q_start, offsets)
    assert win.shape == (bsz, t_last + 1, hi - lo + 1, dof)
    np.testing.assert_array_equal(win, reference_windows(q, q_start, offsets))
    # the slot of offset 0 is q_t itself: q_0 at t = 0, then the free knots
    np.testing.assert_array_equal(win[:, 0, -lo], q_start[:, 1])
    np.testing.assert_array_equal(win[:, 1:, -lo], q)


@SETTINGS
@given(traj=trajectories(), dt=st.floats(1e-3, 1.0))
@example(traj=fixed_trajectory(bsz=1, t_last=1, dof=1), dt=0.008)
def test_velocity_and_acceleration_formulas(traj, dt):
    q, q_start = traj
    bsz, t_last, dof = q.shape
    win = stencil.windows(q, q_start, stencil.DYNAMICS_OFFSETS)
    v = stencil.velocity(win, dt)
    a = stencil.acceleration(win, dt)
    assert v.shape == a.shape == (bsz, t_last + 1, dof)
    for t in range(t_last + 1):
        prev, cur, nxt = (knot(q, q_start, t + o) for o in (-1, 0, 1))
        np.testing.assert_allclose(v[:, t], (nxt - cur) / dt, rtol=1e-12, atol=1e-12 / dt)  # eq. 5
        np.testing.assert_allclose(a[:, t], (nxt + prev - 2 * cur) / dt**2, rtol=1e-12, atol=1e-12 / dt**2)  # eq. 6
    # v_T = 0 (q_{T+1} = q_T); a_T = (q_{T-1} − q_T)/Δt²
    np.testing.assert_allclose(v[:, -1], 0.0, atol=1e-12 / dt)
    q_before_last = q[:, -2] if t_last > 1 else q_start[:, 1]
    np.testing.assert_allclose(a[:, -1], (q_before_last - q[:, -1]) / dt**2, rtol=1e-12, atol=1e-12 / dt**2)
    # v_0 and a_0 use q_{-1}, q_0 (start) and q_1
    np.testing.assert_allclose(v[:, 0], (q[:, 0] - q_start[:, 1]) / dt, rtol=1e-12, atol=1e-12 / dt)
    np.testing.assert_allclose(
        a[:, 0], (q[:, 0] + q_start[:, 0] - 2 * q_start[:, 1]) / dt**2, rtol=1e-12, atol=1e-12 / dt**2
    )


def test_velocity_at_rest_start_is_zero():
    q_start = np.tile(np.array([[0.3, -1.0]]), (1, 2, 1))  # q_{-1} = q_0
    q = np.tile(q_start[:, :1], (1, 4, 1))  # the whole trajectory at rest
    win = stencil.windows(q, q_start, stencil.DYNAMICS_OFFSETS)
    np.testing.assert_array_equal(stencil.velocity(win, 0.008), 0.0)
    np.testing.assert_allclose(stencil.acceleration(win, 0.008), 0.0, atol=1e-9)


def apply_folded(free: np.ndarray, start_jac: np.ndarray, offsets, q: np.ndarray, q_start: np.ndarray) -> np.ndarray:
    """r_t = Σ_s free[t, :, s] q_{t+o_s} over free knots 1..T + start_jac[t] (q_{-1}, q_0)."""
    t_last = q.shape[1]
    r = np.einsum("btmkd,bkd->btm", start_jac, q_start)
    for t in range(t_last + 1):
        for s, o in enumerate(offsets):
            k = t + o
            if 1 <= k <= t_last:
                r[:, t] += np.einsum("bmd,bd->bm", free[:, t, :, s], q[:, k - 1])
    return r


@st.composite
def fold_cases(draw, bsz: tuple[int, int] = (1, 3), m: tuple[int, int] = (1, 3)):
    """(offsets, a window Jacobian [B, T+1, m, S, D], three trajectories to apply it to); B and m in the ranges."""
    lo, hi, t_last = draw(los), draw(his), draw(horizons)
    bsz, m, dof = draw(st.integers(*bsz)), draw(st.integers(*m)), draw(st.integers(1, 3))
    offsets = tuple(range(lo, hi + 1))
    jac = draw(arrays((bsz, t_last + 1, m, len(offsets), dof)))
    knots = draw(arrays((3, bsz, t_last + 2, dof)))  # one array for the three trajectories
    return offsets, jac, [(k[:, 2:], k[:, :2]) for k in knots]


def fixed_fold_case(lo: int, hi: int, t_last: int, bsz: int, m: int, dof: int):
    """An @example's case for ``fold_cases``."""
    offsets = tuple(range(lo, hi + 1))
    jac = np.cos(np.arange(bsz * (t_last + 1) * m * len(offsets) * dof)).reshape(bsz, t_last + 1, m, len(offsets), dof)
    q, q_start = fixed_trajectory(bsz, t_last, dof)
    return offsets, jac, [(q, q_start), (-q, q_start), (q**2, np.sin(q_start))]


@SETTINGS
@given(fold_cases())
@example(fixed_fold_case(lo=-3, hi=3, t_last=1, bsz=1, m=2, dof=2))  # T = 1, stencil width 7
@example(fixed_fold_case(lo=-1, hi=1, t_last=1, bsz=2, m=1, dof=3))  # the dynamics stencil with T = 1
@example(fixed_fold_case(lo=-2, hi=3, t_last=3, bsz=1, m=1, dof=1))  # T smaller than the width
@example(fixed_fold_case(lo=0, hi=0, t_last=2, bsz=1, m=1, dof=1))
def test_fold_boundary_is_exact(case):
    offsets, jac, trajs = case
    bsz, t_last, m, dof = jac.shape[0], jac.shape[1] - 1, jac.shape[2], jac.shape[4]
    jac_copy = jac.copy()
    free, start_jac = stencil.fold_boundary(jac, offsets, start=True)
    np.testing.assert_array_equal(jac, jac_copy)  # input untouched
    assert free.shape == jac.shape
    assert start_jac.shape == (bsz, t_last + 1, m, 2, dof)
    # slots that are not free knots carry nothing
    for t in range(t_last + 1):
        for s, o in enumerate(offsets):
            if not 1 <= t + o <= t_last:
                np.testing.assert_array_equal(free[:, t, :, s], 0.0)
    # the folded map reproduces the linear map through the windows, for several q
    for q, q_start in trajs:
        win = stencil.windows(q, q_start, offsets)
        r = np.einsum("btmsd,btsd->btm", jac, win)
        np.testing.assert_allclose(apply_folded(free, start_jac, offsets, q, q_start), r, rtol=1e-12, atol=1e-12)
    # start=False: the same free part, no start Jacobian
    free2, none = stencil.fold_boundary(jac, offsets)
    assert none is None
    np.testing.assert_array_equal(free2, free)


@SETTINGS
@given(fold_cases(bsz=(1, 1), m=(2, 2)))
def test_fold_boundary_gives_the_derivative(case):
    """The folded blocks are ∂r/∂q_k: finite differences of r(q) (linear, so exact up to rounding)."""
    offsets, jac, ((q, q_start), *_) = case
    t_last, dof = jac.shape[1] - 1, jac.shape[4]
    free, start_jac = stencil.fold_boundary(jac, offsets, start=True)

    def r(q_, qs_):
        return np.einsum("btmsd,btsd->btm", jac, stencil.windows(q_, qs_, offsets))[0]

    base = r(q, q_start)
    for k in range(1, t_last + 1):
        for i in range(dof):
            dq = q.copy()
            dq[0, k - 1, i] += 1.0
            col = r(dq, q_start) - base  # [T+1, m]
            expected = np.zeros_like(col)
            for t in range(t_last + 1):
                for s, o in enumerate(offsets):
                    if t + o == k:
                        expected[t] += free[0, t, :, s, i]
            np.testing.assert_allclose(expected, col, atol=1e-12)
    for which in (0, 1):
        for i in range(dof):
            dqs = q_start.copy()
            dqs[0, which, i] += 1.0
            np.testing.assert_allclose(start_jac[0, :, :, which, i], r(q, dqs) - base, atol=1e-12)


@pytest.mark.parametrize("offsets", [(1, 2), (-1, 1), (), (-2, -1), (0, 2), (1, 0), (0, -1)])
def test_check_offsets_rejects(offsets):
    with pytest.raises(ValueError, match="consecutive"):
        stencil.check_offsets(offsets)


@pytest.mark.parametrize(
    "offsets, expected", [((0,), (0, 0)), ((-2, -1, 0, 1), (-2, 1)), ((-1, 0, 1), (-1, 1)), ((0, 1, 2), (0, 2))]
)
def test_check_offsets_accepts(offsets, expected):
    assert stencil.check_offsets(offsets) == expected


def test_windows_rejects_bad_offsets():
    with pytest.raises(ValueError):
        stencil.windows(np.zeros((1, 3, 2)), np.zeros((1, 2, 2)), (1, 2))

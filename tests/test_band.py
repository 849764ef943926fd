"""Property tests of the band Gauss–Newton assembly and the batched band Cholesky solve (eqs. 14, 15).

Every band result is checked against a dense reference built here from scratch: an explicit
dense Jacobian J ``[B, rows·m, n·d]`` (each block placed at its knot, out-of-range knots
skipped), H = Jᵀ diag(w) J, g = Jᵀ c, and ``numpy.linalg.solve`` on H + λI.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from _strategies import arrays, floats, spd_band
from hypothesis import example, given, settings
from hypothesis import strategies as st

from bandprec.linalg import band

# every test on the compiled kernels and on the Python reference path (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("kernel_path")

SETTINGS = settings(max_examples=30, deadline=None)


# --------------------------------------------------------------------------- helpers


@st.composite
def stencils(draw, bsz: int, rows: int, m: int, s_len: int, d: int, first: int):
    """(blocks [B, rows, m, S, d] in ±3, weights [B, rows, m] in [0, 2] with some exact zeros (non-negative, not
    positive), first). One array is drawn for both: the weights are its last column, mapped to
    max(0, 1.25 (x + 0.6)), zero for a fifth of [−1, 1]."""
    raw = draw(arrays((bsz, rows, m, s_len * d + 1), -1.0, 1.0))
    blocks = 3.0 * raw[..., :-1].reshape(bsz, rows, m, s_len, d)
    return blocks, np.maximum(0.0, 1.25 * (raw[..., -1] + 0.6)), first


@st.composite
def sized_stencils(draw):
    """(n, one stencil) with B, d drawn and the stencil's sizes drawn in the ranges of ``stencil_sizes``."""
    bsz, n, d = draw(st.integers(1, 4)), draw(st.integers(1, 12)), draw(st.integers(1, 4))
    s_len, m, rows, first_shift = (draw(stencil_sizes[k]) for k in ("s_len", "m", "rows", "first_shift"))
    first = first_shift - (s_len - 1) // 2  # slots fall before 0 and (rows > n) beyond n − 1
    return n, draw(stencils(bsz, rows, m, s_len, d, first))


def fixed_stencil(bsz, n, d, s_len, m, rows, first_shift):
    """An @example's case for ``sized_stencils``: fixed data of the given sizes."""
    rng = np.random.default_rng(0)
    weights = rng.uniform(0.0, 2.0, (bsz, rows, m)) * (np.arange(rows * m).reshape(1, rows, m) % 5 != 0)
    return n, (rng.standard_normal((bsz, rows, m, s_len, d)), weights, first_shift - (s_len - 1) // 2)


def dense_jacobian(blocks: np.ndarray, first: int, n: int) -> np.ndarray:
    """J[b, t·m + i, k·d + j] = blocks[b, t, i, s, j] for knot k = t + first + s in 0..n-1."""
    bsz, rows, m, s_len, d = blocks.shape
    jac = np.zeros((bsz, rows * m, n * d))
    for t in range(rows):
        for s in range(s_len):
            k = t + first + s
            if 0 <= k < n:
                jac[:, t * m : (t + 1) * m, k * d : (k + 1) * d] = blocks[:, t, :, s, :]
    return jac


def dense_gauss_newton(stencils, n: int) -> np.ndarray:
    out = 0.0
    for blocks, weights, first in stencils:
        jac = dense_jacobian(blocks, first, n)
        w = weights.reshape(weights.shape[0], -1)
        out = out + np.einsum("bri,br,brj->bij", jac, w, jac)
    return out


def dense_gradient(stencils, n: int) -> np.ndarray:
    out = 0.0
    for blocks, coeff, first in stencils:
        jac = dense_jacobian(blocks, first, n)
        out = out + np.einsum("bri,br->bi", jac, coeff.reshape(coeff.shape[0], -1))
    return out


def to_dense(ab: np.ndarray) -> np.ndarray:
    """``band_to_dense`` of the meaningful part of ``ab``: offsets r ≥ N hold no matrix entry.

    (``band_to_dense`` itself fails for N < u ≤ 2N − 2; see ``test_band_to_dense_wide_band``.)
    """
    return band.band_to_dense(ab[:, :, : min(ab.shape[2], ab.shape[1])])


def assert_close(actual: np.ndarray, expected: np.ndarray, rel: float) -> None:
    scale = max(1.0, float(np.max(np.abs(expected), initial=0.0)))
    err = float(np.max(np.abs(actual - expected), initial=0.0))
    assert err <= rel * scale, f"max error {err:.3e} > {rel:.0e} · {scale:.3e}"


def random_spd_band(rng: np.random.Generator, bsz: int, size: int, u: int) -> np.ndarray:
    """Well-conditioned SPD matrices of half-bandwidth u (strictly diagonally dominant), dense."""
    a = rng.standard_normal((bsz, size, size))
    a = a + a.transpose(0, 2, 1)
    i, j = np.indices((size, size))
    a[:, np.abs(i - j) > u] = 0.0
    off = np.abs(a).sum(axis=2) - np.abs(np.diagonal(a, axis1=1, axis2=2))
    diag = off + rng.uniform(1.0, 3.0, (bsz, size))
    a[:, np.arange(size), np.arange(size)] = diag
    return a


# --------------------------------------------------------------------------- assembly


stencil_sizes = dict(
    s_len=st.integers(1, 4),
    m=st.integers(1, 5),
    rows=st.integers(1, 14),
    first_shift=st.integers(-5, 3),
)


@SETTINGS
@given(sized_stencils())
@example(fixed_stencil(bsz=2, n=1, d=3, s_len=4, m=2, rows=3, first_shift=-3))  # n < S, every row clipped
@example(fixed_stencil(bsz=1, n=12, d=1, s_len=1, m=1, rows=12, first_shift=0))  # diagonal H
def test_gauss_newton_equals_dense(case):
    n, st_ = case
    bsz, rows, m, s_len, d = st_[0].shape
    ab = band.gauss_newton([st_], n)
    assert ab.shape == (bsz, n * d, s_len * d)
    expected = dense_gauss_newton([st_], n)
    assert_close(to_dense(ab), expected, 1e-12)
    # the band really holds the lower triangle: re-banding the reference gives the same entries
    u_eff = min(s_len * d, n * d) - 1
    assert_close(ab[:, :, : u_eff + 1] * _valid_mask(n * d, u_eff + 1), band.dense_to_band(expected, u_eff), 1e-12)


def _valid_mask(size: int, u1: int) -> np.ndarray:
    j, r = np.indices((size, u1))
    return (j + r < size).astype(float)


@st.composite
def two_stencils(draw):
    """(n, two stencils of B, d in common, each with its own sizes and first slot, a damping, a right-hand side)."""
    bsz, n, d = draw(st.integers(1, 4)), draw(st.integers(1, 12)), draw(st.integers(1, 4))
    pair = []
    for _ in range(2):
        s_len, m, rows, first = draw(st.integers(1, 4)), draw(st.integers(1, 5)), draw(st.integers(1, 14)), draw(
            st.integers(-5, 3)
        )
        pair.append(draw(stencils(bsz, rows, m, s_len, d, first)))
    return n, pair, draw(floats(0.1, 2.0)), draw(arrays((bsz, n * d)))


@SETTINGS
@given(two_stencils())
def test_gauss_newton_two_stencils_is_sum(case):
    n, (a, b), lam, rhs = case
    bsz, d, s1, s2 = a[0].shape[0], a[0].shape[4], a[0].shape[3], b[0].shape[3]
    ab = band.gauss_newton([a, b], n)
    assert ab.shape == (bsz, n * d, max(s1, s2) * d)
    expected = dense_gauss_newton([a, b], n)
    assert_close(to_dense(ab), expected, 1e-12)
    # order of the stencils does not matter
    assert_close(to_dense(band.gauss_newton([b, a], n)), expected, 1e-12)
    # end to end: with damping the assembled band solves like the dense matrix
    x = band.solve(ab, rhs, damping=lam)
    ref = np.linalg.solve(expected + lam * np.eye(n * d), rhs[..., None])[..., 0]
    assert_close(x, ref, 1e-9)


@st.composite
def gradient_stencils(draw):
    """(n, one or two stencils of blocks and signed coefficients)."""
    bsz, n, d = draw(st.integers(1, 4)), draw(st.integers(1, 12)), draw(st.integers(1, 4))
    s_len, m, rows, first = (draw(stencil_sizes[k]) for k in ("s_len", "m", "rows", "first_shift"))
    sizes = [(rows, m, s_len, first)]
    if draw(st.booleans()):
        sizes.append((draw(st.integers(1, 9)), 2, draw(st.integers(1, 4)), draw(st.integers(-4, 2))))
    out = []
    for rows, m, s_len, first in sizes:  # blocks and coefficients (the last column) from one array
        raw = draw(arrays((bsz, rows, m, s_len * d + 1)))
        out.append((raw[..., :-1].reshape(bsz, rows, m, s_len, d), raw[..., -1], first))
    return n, out


@SETTINGS
@given(gradient_stencils())
def test_gradient_equals_dense(case):
    n, stencils_ = case
    bsz, d = stencils_[0][0].shape[0], stencils_[0][0].shape[4]
    g = band.gradient(stencils_, n)
    assert g.shape == (bsz, n, d)
    assert_close(g.reshape(bsz, n * d), dense_gradient(stencils_, n), 1e-12)


def test_gauss_newton_known_small_case():
    # r_t = q_{t+1} − q_t (d = 1, first = 0, S = 2) over 3 knots with unit weights, rows 0..2:
    # rows 0, 1 are full differences, row 2 only sees knot 2 (knot 3 is outside).
    blocks = np.array([-1.0, 1.0]).reshape(1, 1, 1, 2, 1).repeat(3, axis=1)
    h = to_dense(band.gauss_newton([(blocks, np.ones((1, 3, 1)), 0)], 3))[0]
    np.testing.assert_array_equal(h, [[1, -1, 0], [-1, 2, -1], [0, -1, 2]])


def test_assembly_rejects_bad_stencils():
    blocks = np.zeros((2, 3, 1, 2, 1))
    with pytest.raises(ValueError, match="at least one"):
        band.gauss_newton([], 3)
    with pytest.raises(ValueError, match=r"\[B, rows, m, S, d\]"):
        band.gauss_newton([(blocks[0], np.zeros((3, 1)), 0)], 3)
    with pytest.raises(ValueError, match="weights"):
        band.gauss_newton([(blocks, np.zeros((2, 3, 2)), 0)], 3)
    with pytest.raises(ValueError, match="coefficients"):
        band.gradient([(blocks, np.zeros((2, 4, 1)), 0)], 3)
    with pytest.raises(ValueError, match="share"):
        band.gauss_newton([(blocks, np.zeros((2, 3, 1)), 0), (np.zeros((1, 3, 1, 2, 1)), np.zeros((1, 3, 1)), 0)], 3)


# --------------------------------------------------------------------------- solve


@st.composite
def solve_cases(draw):
    """(dense SPD band matrices, half-bandwidth u (may exceed N − 1), junk for the offsets beyond N − 1, rhs)."""
    bsz, size, u = draw(st.integers(1, 5)), draw(st.integers(1, 40)), draw(st.integers(0, 12))
    junk = draw(arrays((bsz, size, max(0, u - size + 1))))
    return draw(spd_band(bsz, size, u)), u, junk, draw(arrays((bsz, size)))


def fixed_solve_case(bsz, size, u):
    """An @example's case for ``solve_cases``: a fixed diagonally dominant band matrix."""
    rng = np.random.default_rng(3)
    return random_spd_band(rng, bsz, size, u), u, rng.standard_normal((bsz, size, max(0, u - size + 1))), np.ones(
        (bsz, size)
    )


@SETTINGS
@given(case=solve_cases(), damping=st.one_of(st.just(0.0), st.floats(1e-6, 10.0)))
@example(case=fixed_solve_case(bsz=2, size=3, u=7), damping=0.0)  # band wider than the matrix
def test_solve_equals_dense(case, damping):
    dense, u, junk, rhs = case
    bsz, size, _ = dense.shape
    ab = band.dense_to_band(dense, min(u, size - 1))
    if u > size - 1:  # a wide band: the extra offsets hold no entry (fill them with junk)
        ab = np.concatenate([ab, junk], axis=2)
    ab_copy, rhs_copy = ab.copy(), rhs.copy()
    x = band.solve(ab, rhs, damping=damping)
    ref = np.linalg.solve(dense + damping * np.eye(size), rhs[..., None])[..., 0]
    assert x.shape == (bsz, size)
    rel = np.linalg.norm(x - ref) / max(np.linalg.norm(ref), 1e-300)
    assert rel <= 1e-9, rel
    np.testing.assert_array_equal(ab, ab_copy)
    np.testing.assert_array_equal(rhs, rhs_copy)
    assert x is not rhs and not np.shares_memory(x, rhs)


def test_solve_damping_makes_zero_matrix_solvable():
    ab = np.zeros((2, 5, 3))
    rhs = np.arange(10.0).reshape(2, 5)
    np.testing.assert_allclose(band.solve(ab, rhs, damping=4.0), rhs / 4.0, rtol=1e-15)
    with pytest.raises(band.NotPositiveDefiniteError):
        band.solve(ab, rhs)


@st.composite
def round_trip_cases(draw):
    """(dense SPD band matrices [3, N, N], u ≤ N − 1, band storage [2, N, u + 1])."""
    size = draw(st.integers(1, 30))
    u = min(draw(st.integers(0, 6)), size - 1)
    return draw(spd_band(3, size, u)), u, draw(arrays((2, size, u + 1)))


@SETTINGS
@given(round_trip_cases())
def test_round_trip(case):
    dense, u, ab2 = case
    size = dense.shape[1]
    ab = band.dense_to_band(dense, u)
    assert ab.shape == (3, size, u + 1)
    np.testing.assert_array_equal(band.band_to_dense(ab), dense)
    # and the other way, for band storage whose unused corner (j + r ≥ N) is zero
    ab2 = ab2 * _valid_mask(size, u + 1)
    np.testing.assert_array_equal(band.dense_to_band(band.band_to_dense(ab2), u), ab2)
    dense2 = band.band_to_dense(ab2)
    np.testing.assert_array_equal(dense2, dense2.transpose(0, 2, 1))


@st.composite
def indefinite_cases(draw):
    """(dense SPD band matrices [4, N, N], u ≤ N − 1, a right-hand side [4, N])."""
    size = draw(st.integers(1, 25))
    u = min(draw(st.integers(0, 6)), size - 1)
    return draw(spd_band(4, size, u)), u, draw(arrays((4, size)))


@SETTINGS
@given(case=indefinite_cases(), pos=st.integers(0, 24), bad=st.integers(0, 3))
@example(case=(random_spd_band(np.random.default_rng(0), 4, 6, 2), 2, np.ones((4, 6))), pos=3, bad=2)
def test_not_positive_definite_names_sample(case, pos, bad):
    dense, u, rhs = case
    size = dense.shape[1]
    pos = pos % size
    dense = dense.copy()
    dense[bad, pos, pos] = -5.0 - np.abs(dense[bad]).sum()  # indefinite; leading minors 1..pos stay PD
    ab = band.dense_to_band(dense, u)
    with pytest.raises(band.NotPositiveDefiniteError) as info:
        band.solve(ab, rhs)
    err = info.value
    assert err.sample == bad
    assert err.minor == pos + 1
    assert f"batch element {bad} " in str(err)
    assert isinstance(err, np.linalg.LinAlgError)
    # a damping that restores positive definiteness makes it solvable
    assert np.all(np.isfinite(band.solve(ab, np.ones((4, size)), damping=2 * abs(dense[bad, pos, pos]))))


@pytest.mark.parametrize("where", ["ab", "rhs"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("sample", [0, 2])
def test_solve_rejects_non_finite(where, value, sample):
    rng = np.random.default_rng(sample)
    ab = band.dense_to_band(random_spd_band(rng, 4, 7, 2), 2)
    rhs = rng.standard_normal((4, 7))
    (ab if where == "ab" else rhs)[sample, 3, ...] = value
    what = "Gauss-Newton matrix" if where == "ab" else "gradient"
    with pytest.raises(ValueError, match=re.escape(f"the {what} of batch element {sample} is not finite")):
        band.solve(ab, rhs)


@pytest.mark.parametrize(
    "ab_shape, rhs_shape",
    [((7, 3), (7,)), ((2, 7, 3), (2, 6)), ((2, 7, 3), (3, 7)), ((2, 7, 3), (2, 7, 1)), ((2, 7, 3, 1), (2, 7))],
)
def test_solve_rejects_wrong_shapes(ab_shape, rhs_shape):
    ab = np.zeros(ab_shape)
    ab[..., 0] = 1.0
    with pytest.raises(ValueError, match="must be"):
        band.solve(ab, np.ones(rhs_shape))


def test_band_to_dense_wide_band():
    # gauss_newton gives u + 1 = S·d columns even when n < S: here N = 3, u = 5.
    rng = np.random.default_rng(0)
    blocks = rng.standard_normal((1, 1, 2, 2, 3))
    ab = band.gauss_newton([(blocks, np.ones((1, 1, 2)), 0)], 1)
    assert ab.shape == (1, 3, 6)
    j = blocks[0, 0, :, 0, :]  # slot 1 is knot 1, outside n = 1
    np.testing.assert_allclose(band.band_to_dense(ab)[0], j.T @ j, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(band.dense_to_band(band.band_to_dense(ab), 5), ab, atol=1e-12)

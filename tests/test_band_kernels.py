"""The compiled band kernels (assembly of H and g, H x, the band solve, the trust-region steps) against the
Python reference path, on random stencils, broadcast views and badly conditioned bands."""

from __future__ import annotations

import numpy as np
import pytest
from _strategies import arrays, banded_factors, floats
from hypothesis import given, settings
from hypothesis import strategies as st

from bandprec._native import kernels
from bandprec.linalg import band
from bandprec.linalg.trust_region import trust_region_steps

pytestmark = pytest.mark.skipif(not kernels.available(), reason="bandprec._native._kernels is not built")

def on_both_paths(monkeypatch: pytest.MonkeyPatch, fn):
    """``fn()`` with the compiled kernels and with the Python reference (BANDPREC_KERNELS)."""
    out = []
    for path in ("compiled", "python"):
        monkeypatch.setenv("BANDPREC_KERNELS", path)
        out.append(fn())
    monkeypatch.delenv("BANDPREC_KERNELS")
    return out


def close(got: np.ndarray, want: np.ndarray, rel: float = 1e-12) -> None:
    scale = max(1e-300, float(np.max(np.abs(want)))) if want.size else 1.0
    np.testing.assert_allclose(got, want, rtol=0, atol=rel * scale)


WEIGHTS = st.one_of(st.just(0.0), floats(0.0, 2.0))  # some rows weigh nothing


@st.composite
def random_stencils(draw, bsz: int, n: int, d: int) -> list[band.Stencil]:
    """1–3 stencils of drawn widths, offsets and magnitudes; some blocks and weights broadcast views."""
    out = []
    for _ in range(draw(st.integers(1, 3))):
        s_len, m = draw(st.integers(1, 3)), draw(st.integers(1, 4))
        rows = n + 1
        first = draw(st.integers(-s_len, 1))
        lead = (bsz if draw(st.booleans()) else 1, rows if draw(st.booleans()) else 1)
        magnitude = 10.0 ** draw(floats(-3.0, 5.0))
        blocks = np.broadcast_to(draw(arrays((*lead, m, s_len, d))) * magnitude, (bsz, rows, m, s_len, d))
        weights = draw(arrays((bsz, rows, m), elements=WEIGHTS))
        if draw(st.booleans()):
            weights = np.broadcast_to(weights[:1, :1], weights.shape)
        out.append((blocks, weights, first))
    return out


@st.composite
def assembly_cases(draw):
    bsz, n, d = draw(st.integers(1, 4)), draw(st.integers(1, 12)), draw(st.integers(1, 3))
    return n, draw(random_stencils(bsz, n, d))


@settings(max_examples=60, deadline=None)
@given(case=assembly_cases(), threads=st.integers(1, 3))
def test_assembly_matches_python(case, threads):
    n, stencils = case
    bsz, d = stencils[0][0].shape[0], stencils[0][0].shape[4]
    with pytest.MonkeyPatch.context() as mp:
        h = on_both_paths(mp, lambda: band.gauss_newton(stencils, n, threads=threads))
        g = on_both_paths(mp, lambda: band.gradient(stencils, n, threads=threads))
    assert h[0].shape == h[1].shape and g[0].shape == (bsz, n, d)
    for b in range(bsz):  # each sample to its own scale
        close(h[0][b], h[1][b])
        close(g[0][b], g[1][b])


@st.composite
def spd_band(draw, bsz: int, size: int, u: int, decades: float) -> np.ndarray:
    """Band storage of positive definite band matrices with eigenvalues over ``decades`` decades: JᵀJ of band
    Jacobians [N + u, N] whose diagonal is bounded away from zero (tests/_strategies.banded_factors), columns
    scaled over ``decades``/2 decades; J's entries that would couple unknowns further than u apart are zero."""
    j = draw(banded_factors(bsz, size + u, size, u // 2, wrap=False)) * np.logspace(0, -decades / 2, size)
    dense = j.transpose(0, 2, 1) @ j + 1e-12 * np.eye(size)
    return band.dense_to_band(dense, u)


@st.composite
def band_cases(draw, max_bsz: int, min_size: int, max_size: int, min_u: int, decades: float):
    """(band storage [B, N, u + 1] of SPD matrices, a vector [B, N])."""
    bsz, size, u = draw(st.integers(1, max_bsz)), draw(st.integers(min_size, max_size)), draw(st.integers(min_u, 6))
    return draw(spd_band(bsz, size, u, decades)), draw(arrays((bsz, size)))


@settings(max_examples=40, deadline=None)
@given(case=band_cases(4, 1, 40, 0, 6.0), threads=st.integers(1, 3), damping=st.sampled_from([0.0, 1e-3, 1.0]))
def test_matvec_and_solve_match_python(case, threads, damping):
    ab, x = case
    with pytest.MonkeyPatch.context() as mp:
        hx = on_both_paths(mp, lambda: band.matvec(ab, x, threads=threads))
        sol = on_both_paths(mp, lambda: band.solve(ab, x, damping=damping, threads=threads))
    np.testing.assert_array_equal(hx[0], hx[1])  # the same sums in the same order
    np.testing.assert_array_equal(sol[0], sol[1])  # the same dpbsv (SciPy's LAPACK)


@st.composite
def low_rank_parts(draw, bsz: int, size: int, rank: int) -> list[np.ndarray | None]:
    """A [N, rank] low-rank factor for most samples (none where rank = 0)."""
    return [draw(arrays((size, rank))) if rank and draw(st.booleans()) else None for _ in range(bsz)]


@st.composite
def trust_region_cases(draw):
    """(band storage, gradients of magnitudes over 4 decades, low-rank parts)."""
    ab, g = draw(band_cases(5, 2, 60, 1, 8.0))
    bsz, size = g.shape
    g = g * 10.0 ** draw(arrays((bsz, 1), -2.0, 2.0))
    return ab, g, draw(low_rank_parts(bsz, size, draw(st.integers(0, 3))))


@settings(max_examples=40, deadline=None)
@given(case=trust_region_cases(), radius=st.floats(1e-3, 1e3), min_damping=st.sampled_from([0.0, 1e-6, 1e-2]),
       threads=st.integers(1, 3))
def test_trust_region_steps_match_python(case, radius, min_damping, threads):
    """The same Moré–Sorensen iterates: steps, dampings and curvatures agree to rounding (1e-9 relative)."""
    ab, g, low_rank = case
    bsz = len(g)
    with pytest.MonkeyPatch.context() as mp:
        got, want = on_both_paths(
            mp, lambda: trust_region_steps(ab, g, radius, min_damping=min_damping, low_rank=low_rank, threads=threads)
        )
    np.testing.assert_array_equal(got.bounded, want.bounded)
    for b in range(bsz):
        close(got.steps[b], want.steps[b], 1e-9)
        close(got.damping[b : b + 1], want.damping[b : b + 1], 1e-9)
        close(got.curvature[b : b + 1], want.curvature[b : b + 1], 1e-9)
        assert np.linalg.norm(got.steps[b]) <= radius * (1 + 1e-12)


def test_kernel_arguments_are_checked():
    """The kernels refuse arrays of the wrong shape or kind with a ValueError naming them (no crash)."""
    k = kernels.band_kernels()
    ab, x = np.ones((2, 5, 3)), np.ones((2, 5))
    with pytest.raises(ValueError, match="x must have shape"):
        k.matvec(ab, x[:, :4], np.empty((2, 5)), 1)
    with pytest.raises(ValueError, match="out must be a writeable C-contiguous float64"):
        k.matvec(ab, x, np.empty((5, 2)).T, 1)
    with pytest.raises(ValueError, match="info must be a writeable C-contiguous int32"):
        k.solve(ab, x, 0.0, np.empty((2, 5)), np.zeros(2), 1)
    with pytest.raises(ValueError, match="info must be a writeable C-contiguous int32"):
        k.solve(ab, x, 0.0, np.empty((2, 5)), np.zeros(4, dtype=np.int32)[::2], 1)
    with pytest.raises(ValueError, match="out must not overlap x"):
        y = np.ones((2, 5))
        k.matvec(ab, y, y, 1)
    with pytest.raises(ValueError, match=r"u \+ 1 >= 1"):
        k.matvec(np.ones((2, 5, 0)), x, np.empty((2, 5)), 1)
    with pytest.raises(ValueError, match=r"x must have shape \[2, 5\], got \[2, 4\]"):
        k.matvec(ab, x[:, :4], np.empty((2, 5)), 1)
    with pytest.raises(ValueError, match="band"):
        k.gauss_newton(np.ones((2, 6, 1, 2, 3)), np.ones((2, 6, 1)), 0, np.zeros((2, 15, 3)), 1)
    with pytest.raises(ValueError, match=r"low_rank\[1\] must be \[N, r\] with N = 5"):
        k.trust_region_steps(ab, x, np.ones(2), 0.0, 0.1, 30, [None, np.ones((4, 1))], np.empty((2, 5)), np.empty(2),
                             np.empty(2), 1)
    with pytest.raises(ValueError, match="low_rank"):
        k.trust_region_steps(ab, x, np.ones(2), 0.0, 0.1, 30, [None], np.empty((2, 5)), np.empty(2), np.empty(2), 1)
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        k.matvec(ab, x, np.empty((2, 5)), 0)


def test_not_positive_definite_names_the_sample(monkeypatch):
    ab = np.zeros((3, 4, 2))
    ab[:, :, 0] = 1.0
    ab[1, 2, 0] = -1.0
    for path in ("compiled", "python"):
        monkeypatch.setenv("BANDPREC_KERNELS", path)
        with pytest.raises(band.NotPositiveDefiniteError, match="batch element 1") as err:
            band.solve(ab, np.ones((3, 4)))
        assert err.value.minor == 3

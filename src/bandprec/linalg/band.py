"""The Gauss–Newton matrix H = Jᵀ W J in LAPACK lower band storage, and its batched solve (eqs. 14, 15).

Layout: n knots of d unknowns each, unknown k·d + i for knot k. A *block stencil*
``blocks[b, t, m, s, :]`` is the derivative of residual component m of row t w.r.t.
knot ``t + first + s`` (knots outside 0..n-1 are skipped). H then has half-bandwidth
u = S·d - 1 and is stored as ``ab[b, j, r] = H[j + r, j]`` (r = 0..u),
i.e. the transpose of LAPACK's ``AB`` for ``UPLO = 'L'``; ``ab[b].T`` is that array in
Fortran order, so the solve needs no copy. No dense (n·d)² matrix is ever formed.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import numpy as np
import scipy.linalg.lapack as lapack
import torch

from bandprec._native import kernels

__all__ = [
    "NotPositiveDefiniteError",
    "Stencil",
    "band_to_dense",
    "dense_to_band",
    "gauss_newton",
    "gradient",
    "lower_band",
    "matvec",
    "one_torch_thread",
    "solve",
]


class NotPositiveDefiniteError(np.linalg.LinAlgError):
    """The band Cholesky factorization of batch element ``sample`` failed; ``reason`` says why, if known."""

    def __init__(self, sample: int, minor: int, size: int, reason: str = "") -> None:
        self.sample = sample
        self.minor = minor
        self.size = size
        self.reason = reason
        super().__init__(
            f"the Gauss-Newton matrix of batch element {sample} is not positive definite "
            f"(leading minor {minor} of {size})" + (f": {reason}" if reason else "")
        )

    def __reduce__(self) -> tuple:
        return (type(self), (self.sample, self.minor, self.size, self.reason))


#: One block stencil of H's sum: (blocks ``[B, rows, m, S, d]``, weights or coefficients
#: ``[B, rows, m]``, first): row t's slot s is knot t + first + s.
Stencil = tuple[np.ndarray, np.ndarray, int]


def _check(stencils: Sequence[Stencil], what: str) -> tuple[int, int]:
    if not stencils:
        raise ValueError("at least one block stencil is needed")
    sizes = set()
    for blocks, coeff, _first in stencils:
        if blocks.ndim != 5:
            raise ValueError(f"blocks must be [B, rows, m, S, d], got shape {blocks.shape}")
        if coeff.shape != blocks.shape[:3]:
            raise ValueError(f"{what} must be [B, rows, m] = {blocks.shape[:3]}, got {coeff.shape}")
        sizes.add((blocks.shape[0], blocks.shape[4]))
    if len(sizes) != 1:
        raise ValueError(f"all block stencils must share the batch size and d, got {sorted(sizes)}")
    return sizes.pop()


def _row_range(first: int, slot: int, rows: int, n: int) -> tuple[int, int]:
    """The rows t whose slot ``slot`` is a knot in 0..n-1."""
    return max(0, -first - slot), min(rows, n - first - slot)


@contextlib.contextmanager
def one_torch_thread(when: bool = True) -> Iterator[None]:
    """torch's intra-op threads set to one (if ``when``), and back: small products gain nothing from a parallel
    region, and each region leaves OpenMP threads spinning on the cores the rest of the work needs (unless
    ``OMP_WAIT_POLICY=PASSIVE`` was set before torch loaded)."""
    before = torch.get_num_threads()
    if before == 1 or not when:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def gauss_newton(stencils: Sequence[Stencil], n: int, *, threads: int | None = None) -> np.ndarray:
    """H_b = Σ Σ_t J_tᵀ diag(w_b,t) J_t over the stencils, in band storage ``[B, n·d, S·d]`` (eq. 14).

    S is the widest stencil; each stencil is (blocks, weights, first); blocks and weights may be broadcast
    views. Compiled (:func:`bandprec._native.kernels.band_kernels`): ``threads`` threads over the batch, rows
    of zero weight skipped (so a non-finite block of weight 0 adds nothing, where the reference gives NaN; the
    layer refuses non-finite knots before). Python reference: torch's batched products on one thread
    (:func:`one_torch_thread`).
    """
    compiled = kernels.band_kernels()
    if compiled is None:
        with one_torch_thread():
            return _gauss_newton(stencils, n)
    bsz, d = _check(stencils, "weights")
    ab = np.zeros((bsz, n * d, max(blocks.shape[3] for blocks, _, _ in stencils) * d))
    for blocks, weights, first in stencils:
        compiled.gauss_newton(blocks, weights, int(first), ab, kernels.threads(threads))
    return ab


def _gauss_newton(stencils: Sequence[Stencil], n: int) -> np.ndarray:
    bsz, d = _check(stencils, "weights")
    s_max = max(blocks.shape[3] for blocks, _, _ in stencils)
    # cols[b, k, δ, i, j] = H[(k + δ)·d + i, k·d + j]: the block column of knot k, plus one
    # spare block of zeros for the skewed view below.
    cols = torch.zeros((bsz, n, s_max + 1, d, d), dtype=torch.float64)
    for blocks, weights, first in stencils:
        _, rows, m, s_len, _ = blocks.shape
        contiguous = np.ascontiguousarray(blocks)
        if not contiguous.flags.writeable:  # a read-only view (torch wants writeable memory)
            contiguous = contiguous.copy()
        flat = torch.from_numpy(contiguous.reshape(bsz * rows, m, s_len * d))
        w = torch.from_numpy(np.array(weights, dtype=np.float64).reshape(bsz * rows, m, 1))
        # F_tᵀ diag(w) F_t for every (b, t) in one batched matrix product.
        prod = torch.matmul(flat.transpose(1, 2), flat * w).view(bsz, rows, s_len, d, s_len, d)
        for sj in range(s_len):  # row t's slot sj is the column knot k = t + first + sj
            t0, t1 = _row_range(first, sj, rows, n)
            if t0 < t1:
                k0 = t0 + first + sj
                cols[:, k0 : k0 + t1 - t0, : s_len - sj] += prod[:, t0:t1, sj:, :, sj, :]
    # ab[b, k·d + j, r] = H[k·d + j + r, k·d + j] = cols[b, k, j + r, j] (flattening δ, i): a strided view
    u1 = s_max * d
    st = cols.stride()
    ab = cols.as_strided((bsz, n, d, u1), (st[0], st[1], d + 1, d)).reshape(bsz, n * d, u1).numpy()
    for r in range(1, u1):  # the unused corner (rows beyond N) holds zeros, not parts of skipped knots
        ab[:, max(0, n * d - r) :, r] = 0.0
    return ab


def gradient(stencils: Sequence[Stencil], n: int, *, threads: int | None = None) -> np.ndarray:
    """g_b = Σ Σ_t J_tᵀ c_b,t over the stencils (c = w·r gives the gradient of ½ Σ w ‖r‖²): ``[B, n, d]``."""
    bsz, d = _check(stencils, "coefficients")
    grad = np.zeros((bsz, n, d))
    compiled = kernels.band_kernels()
    if compiled is not None:
        for blocks, coeff, first in stencils:
            compiled.gradient(blocks, coeff, int(first), grad, kernels.threads(threads))
        return grad
    for blocks, coeff, first in stencils:
        rows, s_len = blocks.shape[1], blocks.shape[3]
        per_slot = np.einsum("btmsd,btm->btsd", blocks, coeff)
        for s in range(s_len):
            t0, t1 = _row_range(first, s, rows, n)
            if t0 < t1:
                grad[:, t0 + first + s : t1 + first + s] += per_slot[:, t0:t1, s]
    return grad


def solve(ab: np.ndarray, rhs: np.ndarray, *, damping: float = 0.0, threads: int | None = None) -> np.ndarray:
    """x_b = (H_b + damping·I)⁻¹ rhs_b by LAPACK band Cholesky (``dpbsv``), for every b.

    ``ab`` ``[B, N, u+1]`` (see the module docstring), ``rhs`` ``[B, N]``. A matrix that
    is not positive definite raises :class:`NotPositiveDefiniteError` naming its batch
    element; non-finite input raises ``ValueError``. Neither argument is modified.
    """
    if ab.ndim != 3 or rhs.shape != ab.shape[:2]:
        raise ValueError(f"ab must be [B, N, u+1] and rhs [B, N], got {ab.shape} and {rhs.shape}")
    for name, arr in (("Gauss-Newton matrix", ab), ("gradient", rhs)):
        bad = ~np.isfinite(arr).reshape(arr.shape[0], -1).all(axis=1)
        if bad.any():
            raise ValueError(f"the {name} of batch element {int(np.argmax(bad))} is not finite")
    size = ab.shape[1]
    out = np.empty(rhs.shape)
    compiled = kernels.band_kernels()
    if compiled is not None:  # the same dpbsv (SciPy's LAPACK), threads over the batch
        info = np.zeros(ab.shape[0], dtype=np.int32)
        compiled.solve(ab, rhs, float(damping), out, info, kernels.threads(threads))
        if np.any(info < 0):  # pragma: no cover - an argument error is a bug here
            raise RuntimeError(f"dpbsv: illegal value in argument {-int(info.min())}")
        if np.any(info > 0):
            b = int(np.argmax(info > 0))
            raise NotPositiveDefiniteError(b, int(info[b]), size)
        return out
    for b in range(ab.shape[0]):
        band = lower_band(ab[b])
        if damping:
            band[0] += damping
        _, x, info = lapack.dpbsv(band, rhs[b], lower=1, overwrite_ab=1)
        if info > 0:
            raise NotPositiveDefiniteError(b, int(info), size)
        if info < 0:  # pragma: no cover - an argument error is a bug here
            raise RuntimeError(f"dpbsv: illegal value in argument {-info}")
        out[b] = x
    return out


def matvec(ab: np.ndarray, x: np.ndarray, *, threads: int | None = None) -> np.ndarray:
    """H_b x_b for every b: ``ab`` ``[B, N, u+1]`` in band storage, ``x`` ``[B, N]`` (compiled: the same sums)."""
    compiled = kernels.band_kernels()
    if compiled is not None:
        y = np.empty(x.shape)
        compiled.matvec(np.ascontiguousarray(ab), np.ascontiguousarray(x), y, kernels.threads(threads))
        return y
    size = ab.shape[1]
    y = ab[:, :, 0] * x
    for r in range(1, min(ab.shape[2], size)):
        lower = ab[:, : size - r, r]  # H[j + r, j] for j = 0..N − r − 1
        y[:, r:] += lower * x[:, : size - r]
        y[:, : size - r] += lower * x[:, r:]
    return y


def lower_band(ab: np.ndarray) -> np.ndarray:
    """One matrix ``[N, u+1]`` of band storage as LAPACK's lower band array ``AB`` (``[u+1, N]``, a Fortran-ordered copy)."""
    return ab.T.copy(order="F")


def band_to_dense(ab: np.ndarray) -> np.ndarray:
    """The symmetric dense matrices ``[B, N, N]`` of band storage ``[B, N, u+1]`` (for tests)."""
    bsz, size, u1 = ab.shape
    dense = np.zeros((bsz, size, size))
    for r in range(min(u1, size)):
        idx = np.arange(size - r)
        dense[:, idx + r, idx] = ab[:, : size - r, r]
        dense[:, idx, idx + r] = ab[:, : size - r, r]
    return dense


def dense_to_band(dense: np.ndarray, u: int) -> np.ndarray:
    """Band storage ``[B, N, u+1]`` of the lower triangle of ``[B, N, N]`` matrices (for tests)."""
    bsz, size, _ = dense.shape
    ab = np.zeros((bsz, size, u + 1))
    for r in range(min(u + 1, size)):
        idx = np.arange(size - r)
        ab[:, : size - r, r] = dense[:, idx + r, idx]
    return ab

"""The per-sample trust-region step (bandprec.linalg.trust_region) against dense float64 references, and the
layer's step control on the real UR10: the region holds, the plain step is kept where it fits,
‖s(λ)‖ falls as λ grows, samples stay independent and batch-size invariant.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from _strategies import arrays, away_from_zero, ur10_motions
from _trajectories import DT, D
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.linalg import band
from bandprec.linalg.trust_region import trust_region_steps
from bandprec.residuals import ResidualContext

# every test on the compiled kernels and on the Python reference path (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("kernel_path")

SETTINGS = settings(max_examples=40, deadline=None)


@st.composite
def psd_band(draw, bsz: int, size: int, u: int, spread: float) -> np.ndarray:
    """Positive semi-definite band matrices with eigenvalues spread over ``spread`` decades (dense).

    JᵀJ of a band Jacobian of N or 2N rows (entries only where |i mod N − j| ≤ u // 2), whose entries at
    i mod N = j are at least 0.5 in magnitude (so that the spread comes from the column scales, not from a
    degenerate draw), columns scaled over ``spread`` decades in a drawn order. One array is drawn for the
    batch: J's band entries, row by row, and a last column whose first N entries order the scales."""
    half = u // 2
    raw = draw(arrays((bsz, 2 * size, 2 * half + 2)))
    rows_of = [draw(st.integers(1, 2)) * size for _ in range(bsz)]
    cols = np.arange(2 * size)[:, None] % size + np.arange(-half, half + 1)  # the column of each band entry
    inside = (cols >= 0) & (cols < size)
    out = np.zeros((bsz, size, size))
    for b in range(bsz):
        rows = rows_of[b]
        entries = raw[b, :, :-1].copy()
        entries[:, half] = away_from_zero(entries[:, half] * (2.5 / 3.0))
        jac = np.zeros((2 * size, size))
        r_idx = np.broadcast_to(np.arange(2 * size)[:, None], cols.shape)
        jac[r_idx[inside], cols[inside]] = entries[inside]
        jac = jac[:rows] * np.logspace(-spread / 2, spread / 2, size)[np.argsort(raw[b, :size, -1], kind="stable")]
        h = jac.T @ jac
        i, j = np.indices((size, size))
        h[np.abs(i - j) > u] = 0.0
        w, v = np.linalg.eigh(h)
        h = (v * np.maximum(w, 0.0)) @ v.T  # exactly PSD again after the cut
        h[np.abs(i - j) > u] = 0.0
        w, v = np.linalg.eigh(h)
        out[b] = h + max(0.0, -w.min()) * np.eye(size)
    return out


def dense_step(h: np.ndarray, g: np.ndarray, lam: float) -> np.ndarray:
    return np.linalg.solve(h + lam * np.eye(len(g)), g)


@st.composite
def problems(draw, bsz=(1, 4), size=(1, 40), u=(0, 8), spread=(0.0, 10.0), g_decades: float = 3.0):
    """(dense PSD band matrices, u ≤ N − 1, gradients [B, N] in ±3 times 10^±``g_decades``)."""
    bsz, size = draw(st.integers(*bsz)), draw(st.integers(*size))
    u = min(draw(st.integers(*u)), size - 1)
    dense = draw(psd_band(bsz, size, u, draw(st.floats(*spread))))
    raw = draw(arrays((bsz, size + 1)))  # the gradients, then their decades
    # entries at least 0.1 in magnitude, as a normal draw's are but for a few: the radius is relative to ‖g‖
    # (a zero gradient: test_zero_matrix_and_zero_gradient)
    g = away_from_zero(raw[:, :-1] * (2.9 / 3.0), 0.1)
    return dense, u, g * 10.0 ** (raw[:, -1:] * g_decades / 3.0)


@SETTINGS
@given(
    problem=problems(),
    radius_decades=st.floats(-4.0, 4.0),
    min_damping=st.one_of(st.just(0.0), st.floats(1e-6, 10.0)),
)
def test_step_is_the_damped_solve_and_respects_the_region(problem, radius_decades, min_damping):
    dense, u, g = problem
    bsz = len(g)
    ab = band.dense_to_band(dense, u)
    radius = 10.0**radius_decades * np.linalg.norm(g, axis=1) / 10.0
    out = trust_region_steps(ab, g, radius, min_damping=min_damping, tolerance=0.1)
    norms = np.linalg.norm(out.steps, axis=1)
    assert np.all(norms <= radius * (1 + 1e-9))
    assert np.all(out.damping >= min_damping)
    for b in range(bsz):
        lam = out.damping[b]
        if min_damping == 0 and lam == 0 and np.linalg.cond(dense[b]) > 1e12:
            continue  # the plain solve of a near-singular H: no dense reference to compare within 1e-9
        ref = dense_step(dense[b], g[b], lam)
        assert np.linalg.norm(out.steps[b] - ref) <= 1e-8 * max(np.linalg.norm(ref), 1e-300)
        if out.bounded[b]:
            assert norms[b] >= 0.9 * radius[b] * (1 - 1e-9)
        np.testing.assert_allclose(out.curvature[b], out.steps[b] @ dense[b] @ out.steps[b], rtol=1e-9, atol=1e-300)


@SETTINGS
@given(problem=problems(bsz=(2, 2), size=(1, 30), u=(0, 6), spread=(3.0, 3.0), g_decades=0.0),
       min_damping=st.floats(1e-3, 10.0))
def test_plain_step_is_kept_where_it_fits(problem, min_damping):
    dense, u, g = problem
    plain = np.stack([dense_step(dense[b], g[b], min_damping) for b in range(2)])
    radius = 1.01 * np.linalg.norm(plain, axis=1)
    out = trust_region_steps(band.dense_to_band(dense, u), g, radius, min_damping=min_damping)
    np.testing.assert_array_equal(out.damping, min_damping)
    assert not out.bounded.any()
    np.testing.assert_allclose(out.steps, plain, rtol=1e-9, atol=1e-12)
    # and the same as band.solve with that damping
    np.testing.assert_allclose(out.steps, band.solve(band.dense_to_band(dense, u), g, damping=min_damping), rtol=1e-12)


@SETTINGS
@given(problem=problems(bsz=(1, 1), size=(1, 30), u=(0, 6), spread=(0.0, 8.0), g_decades=0.0),
       lam_decades=arrays((12,), -6.0, 6.0))
def test_step_norm_falls_as_damping_grows(problem, lam_decades):
    dense, u, g = problem
    ab = band.dense_to_band(dense, u)
    lams = np.sort(10.0**lam_decades)
    norms = [np.linalg.norm(band.solve(ab, g, damping=float(lam))) for lam in lams]
    assert all(a >= b * (1 - 1e-12) for a, b in zip(norms, norms[1:]))
    # and the trust-region damping grows as the radius shrinks
    radii = np.linalg.norm(g) * np.logspace(1, -5, 8)
    damping = [trust_region_steps(ab, g, r).damping[0] for r in radii]
    assert all(a <= b for a, b in zip(damping, damping[1:]))


@st.composite
def low_rank_factors(draw, size: int):
    """A [N, r] factor, r in 1..4, of magnitude 10^−2..10^3."""
    return draw(arrays((size, draw(st.integers(1, 4))))) * 10.0 ** draw(st.floats(-2.0, 3.0))


@SETTINGS
@given(problem=problems(bsz=(1, 1), size=(2, 30), u=(0, 6), spread=(6.0, 6.0), g_decades=0.0), data=st.data(),
       radius_decades=st.floats(-3, 3))
def test_low_rank_curvature_enters_by_woodbury(problem, data, radius_decades):
    dense, u, g = problem
    size = g.shape[1]
    low = data.draw(low_rank_factors(size))
    radius = 10.0**radius_decades * np.linalg.norm(g) / 10
    try:
        out = trust_region_steps(band.dense_to_band(dense, u), g, radius, low_rank=[low])
    except ValueError as exc:  # a Woodbury matrix whose Cholesky fails: only for a near-singular H (contract below)
        assume(not ("Woodbury" in str(exc) and np.linalg.cond(dense[0]) >= 1e12))
        raise
    a = dense[0] + low @ low.T
    # Woodbury solves through the band part: accurate where H + λI itself is well conditioned (the module's
    # docstring); a near-singular H made definite only by the low-rank part is outside its contract
    assume(np.linalg.cond(dense[0] + out.damping[0] * np.eye(size)) < 1e12)
    ref = dense_step(a, g[0], out.damping[0])
    # 1e-7, or where it is larger the forward error bound of a backward-stable solve, cond·ε, for the matrix
    # the band path solves through (H + λI) and the one the dense reference solves (A + λI): neither is more
    # accurate than that. Hypothesis found cond(H + λI) = 6e10 with the two 9e-7 apart, and cond(H + λI) = 3e11
    # (A + λI well conditioned) with the two 2e-7 apart, both inside the assumption above.
    lam_eye = out.damping[0] * np.eye(size)
    tol = max(1e-7, np.finfo(float).eps * max(np.linalg.cond(dense[0] + lam_eye), np.linalg.cond(a + lam_eye)))
    assert np.linalg.norm(out.steps[0] - ref) <= tol * np.linalg.norm(ref)
    assert np.linalg.norm(out.steps[0]) <= radius * (1 + 1e-9)
    # sᵀAs to 1e-6, or to the step's own error bound (hypothesis found 1.9e-6 with H over 12 decades, cond 1e12)
    np.testing.assert_allclose(out.curvature[0], out.steps[0] @ a @ out.steps[0], rtol=max(1e-6, 10 * tol))


def test_zero_matrix_and_zero_gradient():
    ab = np.zeros((2, 5, 3))
    g = np.array([[3.0, 4.0, 0.0, 0.0, 0.0], [0.0] * 5])
    out = trust_region_steps(ab, g, 1.0)
    np.testing.assert_allclose(np.linalg.norm(out.steps[0]), 1.0, rtol=0.1)
    np.testing.assert_allclose(out.steps[0] / np.linalg.norm(out.steps[0]), g[0] / 5.0, rtol=1e-12)
    np.testing.assert_array_equal(out.steps[1], 0.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(radius=0.0), "trust radius must be positive"),
        (dict(radius=np.inf), "trust radius must be positive"),
        (dict(radius=1.0, min_damping=-1.0), "min_damping"),
        (dict(radius=1.0, tolerance=1.0), "tolerance"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        trust_region_steps(np.ones((1, 3, 1)), np.ones((1, 3)), **kwargs)


def test_trust_region_config_checks():
    with pytest.raises(ValueError, match="radians per knot"):
        bandprec.TrustRegion(radius=-1.0)
    with pytest.raises(ValueError, match="memory"):
        bandprec.TrustRegion(memory=-1)
    with pytest.raises(TypeError, match="adaptive"):
        bandprec.TrustRegion(adaptive="yes")
    with pytest.raises(TypeError, match="trust_region"):
        bandprec.DynamicsLayer(bandprec.model.robots.ur10(), dt=DT, trust_region=0.1)


# --------------------------------------------------------------------------- the layer on the UR10


@functools.cache
def ur10() -> bandprec.Robot:
    return bandprec.model.robots.ur10()


@st.composite
def batches(draw, bsz: int | tuple[int, int], T: tuple[int, int]):
    """(q [B, T, D], q_start [B, 2, D], a task gradient [B, T, D] as large as a position term's (±150)), all
    samples fast (limits active) or all slow."""
    bsz = bsz if isinstance(bsz, int) else draw(st.integers(*bsz))
    T = draw(st.integers(*T))
    q, q_start = draw(ur10_motions(bsz, T, draw(st.booleans())))
    return q, q_start, draw(arrays((bsz, T, D), -150.0, 150.0))


def _gradient(layer, q, q_start, task, weights=(1.0, 1.0, 5.0), mean=False):
    qt = torch.tensor(q, requires_grad=True)
    q_out, losses = layer(qt, torch.tensor(q_start))
    total = sum(w * losses[k] for w, k in zip(weights, layer.names)) + (q_out * torch.tensor(task)).sum((1, 2))
    (total.mean() if mean else total.sum()).backward()
    return qt.grad.numpy()


def _layer(**kw) -> bandprec.DynamicsLayer:
    kw.setdefault("trust_region", bandprec.TrustRegion(adaptive=False))
    return bandprec.DynamicsLayer(ur10(), dt=DT, **kw)


def _wakes_a_limit(q: np.ndarray, q_start: np.ndarray, step: np.ndarray) -> bool:
    """Whether a limit row inactive at q is active at q − step: the kink the layer's step check looks for."""
    now, ahead = ResidualContext(ur10(), DT, q, q_start), ResidualContext(ur10(), DT, q - step, q_start)
    limits = [t for t in bandprec.default_residuals() if t.name != "torque"]
    return any(np.any((t.residual(now) == 0.0) & (t.residual(ahead) != 0.0)) for t in limits)


@settings(max_examples=8, deadline=None)
@given(batch=batches(3, (3, 30)), radius=st.sampled_from([1e-3, 0.03, 0.3]))
def test_layer_steps_respect_the_region(batch, radius):
    q, q_start, task = batch
    T = q.shape[1]
    grad = _gradient(_layer(trust_region=bandprec.TrustRegion(radius=radius, adaptive=False)), q, q_start, task)
    assert np.all(np.linalg.norm(grad.reshape(3, -1), axis=1) <= radius * np.sqrt(T) * (1 + 1e-9))


@settings(max_examples=8, deadline=None)
@given(batch=batches(2, (3, 20)))
def test_layer_with_a_wide_region_is_the_plain_preconditioned_gradient(batch):
    q, q_start, task = batch
    task = task * 1e-3  # small enough that the plain steps are sane
    wide = _gradient(_layer(trust_region=bandprec.TrustRegion(radius=1e6, adaptive=False), damping=0.5), q, q_start, task)
    plain = _gradient(_layer(trust_region=None, damping=0.5), q, q_start, task)
    # a plain step that crosses into a limit is checked (test_a_step_that_would_cross_a_velocity_limit_unseen_...):
    # outside this property; hypothesis finds such steps with task gradients of one sign over many knots
    assume(not _wakes_a_limit(q, q_start, plain))
    np.testing.assert_allclose(wide, plain, rtol=1e-9, atol=1e-12)


@settings(max_examples=6, deadline=None)
@given(batch=batches((2, 5), (3, 20)), mean=st.booleans())
def test_layer_steps_are_per_sample_and_batch_size_invariant(batch, mean):
    """Sample 0's step does not depend on the samples beside it, nor on a batch mean's 1/B."""
    q, q_start, task = batch
    alone = _gradient(_layer(), q[:1], q_start[:1], task[:1])
    together = _gradient(_layer(), q, q_start, task, mean=mean)
    np.testing.assert_allclose(together[0], alone[0], rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------- the check and the memory


def _reach(knots: int = 20, alpha: float = 1e3):
    """A per-instance problem: the UR10's tool to a target at the last knot, the paper's dynamics weights."""
    kin = bandprec.Kinematics(ur10())
    q0 = torch.tensor([0.0, -1.2, 1.6, -1.97, -1.57, 0.0], dtype=torch.float64)
    target = kin.position(q0 + torch.tensor([0.5, 0.3, -0.3, 0.2, 0.3, 0.0], dtype=torch.float64), "tool0")

    def loss(layer, q, memory=None):
        q_out, losses = layer(q, q0.expand(1, 6), memory=memory)
        reach = alpha * (kin.position(q_out[:, -1], "tool0") - target).square().sum(-1)
        return (losses["torque"] + losses["torque_limit"] + 5 * losses["velocity_limit"] + reach).sum()

    terms = bandprec.default_residuals() + [
        bandprec.FramePosition("tool0", name="reach", time="t", target="p", scale=2**0.5)
    ]
    optimum = bandprec.solve(
        ur10(), q0.expand(1, knots, 6).numpy(), q0[None].numpy(), dt=DT, residuals=terms, weights={"reach": alpha},
        data={"t": np.array([knots * DT]), "p": target[None].numpy()}, tolerance=1e-13, max_iterations=500,
    )
    return q0, loss, float(optimum.loss[0])


def test_plain_sgd_at_learning_rate_one_converges_with_the_defaults():
    """The natural full step of a preconditioned method: the layer learns the sample's radius and the task's
    curvature from its own steps and reaches the per-instance optimum."""
    q0, loss, fstar = _reach()
    for adaptive in (True, False):
        layer = bandprec.DynamicsLayer(ur10(), dt=DT, trust_region=bandprec.TrustRegion(adaptive=adaptive))
        memory = layer.new_memory()
        q = torch.nn.Parameter(q0.expand(1, 20, 6).clone())
        opt = torch.optim.SGD([q], lr=1.0)
        history, pairs = [], 0
        for _ in range(60):
            opt.zero_grad()
            total = loss(layer, q, memory)
            history.append(float(total.detach()))
            total.backward()
            opt.step()
            pairs = max(pairs, len(memory._samples[0].pairs))
        final = float(loss(layer, q.detach()))
        assert max(history) <= 10 * history[0]  # no spike either way
        if adaptive:
            assert final <= 1.01 * fstar, (final, fstar)
            assert pairs > 0  # it learned the task's curvature
        else:
            assert final > 1.01 * fstar  # a fixed region alone does not get there: the memory is what converges


def test_the_memory_learns_nothing_when_samples_change():
    """Training a network: the samples' trajectories never move along their own steps, so every step keeps
    the initial radius and no curvature."""
    q0, loss, _ = _reach(knots=8)
    layer = bandprec.DynamicsLayer(ur10(), dt=DT)
    memory = layer.new_memory()
    net = torch.nn.Linear(3, 8 * 6).double()
    for step in range(4):
        x = torch.rand(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(step))
        q = q0 + 0.01 * net(x).view(3, 8, 6)
        q_out, losses = layer(q, q0.expand(3, 6), memory=memory)
        (losses["torque"] + (q_out**2).sum((1, 2))).sum().backward()
        assert all(not s.pairs and s.radius == layer.trust_region.radius * np.sqrt(8) for s in memory._samples)


def test_a_step_that_would_cross_a_velocity_limit_unseen_is_checked():
    """At 0.88 q̇* the velocity-limit term is inactive (no curvature in H); a task gradient pushing the joint
    faster gives an unchecked step deep over the limit. The layer's checked step keeps to its model."""
    knots = 30
    vmax = ur10().max_velocity[0]
    start = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0])
    q = start + np.outer(np.arange(1, knots + 1) * DT * 0.88 * vmax, np.eye(6)[0])
    q_start = np.stack([start - DT * 0.88 * vmax * np.eye(6)[0], start])
    task = np.zeros((1, knots, 6))
    task[0, :, 0] = -np.linspace(0, 40.0, knots)  # "go faster": the gradient of a pull on joint 0
    layer = _layer(trust_region=bandprec.TrustRegion(radius=1.0, adaptive=False))
    grad = _gradient(layer, q[None], q_start[None], task)
    spec = layer._spec
    ctx = spec.context(q[None], q_start[None])
    residuals = spec.residuals(ctx)
    weights = np.array([[1.0, 1.0, 5.0]])
    _, _, ab, _ = spec.assemble(ctx, residuals, weights)
    g = (spec.assemble(ctx, residuals, weights)[0] + task).reshape(1, -1)
    unchecked = trust_region_steps(ab, g, 1.0 * np.sqrt(knots)).steps.reshape(1, knots, 6)

    def limit_loss(step):
        r = spec.residuals(spec.context(q[None] - step, q_start[None]))
        return 5 * 0.5 * float((r[2] ** 2).sum())

    assert limit_loss(unchecked) > 50.0  # deep over the limit, unseen by H at q
    assert limit_loss(grad) < 0.1 * limit_loss(unchecked)

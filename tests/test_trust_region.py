"""The per-sample trust-region step (bandprec.linalg.trust_region) against dense float64 references, and the
layer's step control on the real UR10: the region holds, the plain step is kept where it fits,
‖s(λ)‖ falls as λ grows, samples stay independent and batch-size invariant.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from _trajectories import DT, D, make_trajectory
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.linalg import band
from bandprec.linalg.trust_region import trust_region_steps

# every test on the compiled kernels and on the Python reference path (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("kernel_path")

SETTINGS = settings(max_examples=40, deadline=None)
seeds = st.integers(0, 2**32 - 1)


def random_psd_band(rng: np.random.Generator, bsz: int, size: int, u: int, spread: float) -> np.ndarray:
    """Positive semi-definite band matrices with eigenvalues spread over ``spread`` decades (dense)."""
    out = np.zeros((bsz, size, size))
    for b in range(bsz):
        rows = rng.integers(1, 3) * size
        jac = rng.standard_normal((rows, size)) * np.logspace(-spread / 2, spread / 2, size)[rng.permutation(size)]
        i, j = np.indices((rows, size))
        jac[np.abs(i % size - j) > u // 2] = 0.0  # a banded Jacobian gives a banded JᵀJ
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


problems = dict(
    seed=seeds,
    bsz=st.integers(1, 4),
    size=st.integers(1, 40),
    u=st.integers(0, 8),
    spread=st.floats(0.0, 10.0),
    radius_decades=st.floats(-4.0, 4.0),
    min_damping=st.one_of(st.just(0.0), st.floats(1e-6, 10.0)),
)


@SETTINGS
@given(**problems)
def test_step_is_the_damped_solve_and_respects_the_region(seed, bsz, size, u, spread, radius_decades, min_damping):
    rng = np.random.default_rng(seed)
    u = min(u, size - 1)
    dense = random_psd_band(rng, bsz, size, u, spread)
    ab = band.dense_to_band(dense, u)
    g = rng.standard_normal((bsz, size)) * 10.0 ** rng.uniform(-3, 3, (bsz, 1))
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
@given(seed=seeds, size=st.integers(1, 30), u=st.integers(0, 6), min_damping=st.floats(1e-3, 10.0))
def test_plain_step_is_kept_where_it_fits(seed, size, u, min_damping):
    rng = np.random.default_rng(seed)
    u = min(u, size - 1)
    dense = random_psd_band(rng, 2, size, u, 3.0)
    g = rng.standard_normal((2, size))
    plain = np.stack([dense_step(dense[b], g[b], min_damping) for b in range(2)])
    radius = 1.01 * np.linalg.norm(plain, axis=1)
    out = trust_region_steps(band.dense_to_band(dense, u), g, radius, min_damping=min_damping)
    np.testing.assert_array_equal(out.damping, min_damping)
    assert not out.bounded.any()
    np.testing.assert_allclose(out.steps, plain, rtol=1e-9, atol=1e-12)
    # and the same as band.solve with that damping
    np.testing.assert_allclose(out.steps, band.solve(band.dense_to_band(dense, u), g, damping=min_damping), rtol=1e-12)


@SETTINGS
@given(seed=seeds, size=st.integers(1, 30), u=st.integers(0, 6), spread=st.floats(0.0, 8.0))
def test_step_norm_falls_as_damping_grows(seed, size, u, spread):
    rng = np.random.default_rng(seed)
    u = min(u, size - 1)
    dense = random_psd_band(rng, 1, size, u, spread)
    ab = band.dense_to_band(dense, u)
    g = rng.standard_normal((1, size))
    lams = np.sort(10.0 ** rng.uniform(-6, 6, 12))
    norms = [np.linalg.norm(band.solve(ab, g, damping=float(lam))) for lam in lams]
    assert all(a >= b * (1 - 1e-12) for a, b in zip(norms, norms[1:]))
    # and the trust-region damping grows as the radius shrinks
    radii = np.linalg.norm(g) * np.logspace(1, -5, 8)
    damping = [trust_region_steps(ab, g, r).damping[0] for r in radii]
    assert all(a <= b for a, b in zip(damping, damping[1:]))


@SETTINGS
@given(seed=seeds, size=st.integers(2, 30), u=st.integers(0, 6), rank=st.integers(1, 4), radius_decades=st.floats(-3, 3))
def test_low_rank_curvature_enters_by_woodbury(seed, size, u, rank, radius_decades):
    rng = np.random.default_rng(seed)
    u = min(u, size - 1)
    dense = random_psd_band(rng, 1, size, u, 6.0)
    low = rng.standard_normal((size, rank)) * 10.0 ** rng.uniform(-2, 3)
    g = rng.standard_normal((1, size))
    radius = 10.0**radius_decades * np.linalg.norm(g) / 10
    out = trust_region_steps(band.dense_to_band(dense, u), g, radius, low_rank=[low])
    a = dense[0] + low @ low.T
    # Woodbury solves through the band part: accurate where H + λI itself is well conditioned (the module's
    # docstring); a near-singular H made definite only by the low-rank part is outside its contract
    assume(np.linalg.cond(dense[0] + out.damping[0] * np.eye(size)) < 1e12)
    ref = dense_step(a, g[0], out.damping[0])
    assert np.linalg.norm(out.steps[0] - ref) <= 1e-7 * np.linalg.norm(ref)
    assert np.linalg.norm(out.steps[0]) <= radius * (1 + 1e-9)
    np.testing.assert_allclose(out.curvature[0], out.steps[0] @ a @ out.steps[0], rtol=1e-6)  # H spans 6 decades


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


def _batch(seed: int, bsz: int, T: int, fast: bool):
    rng = np.random.default_rng(seed)
    qs, starts = zip(*(make_trajectory(rng, T, fast) for _ in range(bsz)))
    task = rng.normal(0.0, 50.0, (bsz, T, D))  # a task gradient as large as a position term's
    return np.stack(qs), np.stack(starts), task


def _gradient(layer, q, q_start, task, weights=(1.0, 1.0, 5.0), mean=False):
    qt = torch.tensor(q, requires_grad=True)
    q_out, losses = layer(qt, torch.tensor(q_start))
    total = sum(w * losses[k] for w, k in zip(weights, layer.names)) + (q_out * torch.tensor(task)).sum((1, 2))
    (total.mean() if mean else total.sum()).backward()
    return qt.grad.numpy()


def _layer(**kw) -> bandprec.DynamicsLayer:
    kw.setdefault("trust_region", bandprec.TrustRegion(adaptive=False))
    return bandprec.DynamicsLayer(ur10(), dt=DT, **kw)


@settings(max_examples=8, deadline=None)
@given(seed=seeds, T=st.integers(3, 30), fast=st.booleans(), radius=st.sampled_from([1e-3, 0.03, 0.3]))
def test_layer_steps_respect_the_region(seed, T, fast, radius):
    q, q_start, task = _batch(seed, 3, T, fast)
    grad = _gradient(_layer(trust_region=bandprec.TrustRegion(radius=radius, adaptive=False)), q, q_start, task)
    assert np.all(np.linalg.norm(grad.reshape(3, -1), axis=1) <= radius * np.sqrt(T) * (1 + 1e-9))


@settings(max_examples=8, deadline=None)
@given(seed=seeds, T=st.integers(3, 20), fast=st.booleans())
def test_layer_with_a_wide_region_is_the_plain_preconditioned_gradient(seed, T, fast):
    q, q_start, task = _batch(seed, 2, T, fast)
    task = task * 1e-3  # small enough that the plain steps are sane
    wide = _gradient(_layer(trust_region=bandprec.TrustRegion(radius=1e6, adaptive=False), damping=0.5), q, q_start, task)
    plain = _gradient(_layer(trust_region=None, damping=0.5), q, q_start, task)
    np.testing.assert_allclose(wide, plain, rtol=1e-9, atol=1e-12)


@settings(max_examples=6, deadline=None)
@given(seed=seeds, T=st.integers(3, 20), fast=st.booleans(), others=st.integers(1, 4), mean=st.booleans())
def test_layer_steps_are_per_sample_and_batch_size_invariant(seed, T, fast, others, mean):
    """Sample 0's step does not depend on the samples beside it, nor on a batch mean's 1/B."""
    q, q_start, task = _batch(seed, 1 + others, T, fast)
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

"""The dynamic loss terms (eqs. 4-10) against an independent reference written from the equations.

Everything runs on the real UR10 (example-robot-data URDF) in float64. The reference
below loads its own, armature-free Pinocchio model and adds the paper's armature by
hand (τ = RNEA(q, v, a) + armature ⊙ a), so it shares no residual code with bandprec.
"""

from __future__ import annotations

import functools

import numpy as np
import pinocchio as pin
import pytest
import torch
from _strategies import arrays, ur10_motions
from _trajectories import ARMATURE, DT, NAMES, TAU_MAX, VEL_MAX, D, central_fd, make_trajectory, ref_clip, ref_model
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.model.robots import ur10
from bandprec.residuals import ResidualContext, RowScaled, TorqueEffort, TorqueLimit, VelocityLimit

C_TAU = 0.9
C_VEL = 0.9
SETTINGS = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])


# ---------------------------------------------------------------------------------------------
# Independent reference
# ---------------------------------------------------------------------------------------------


@functools.cache
def robot() -> bandprec.Robot:
    return ur10()


def extended(q: np.ndarray, q_start: np.ndarray) -> np.ndarray:
    """Knots q_{-1}, q_0, q_1..q_T, q_{T+1} = q_T: row i is knot i - 1."""
    return np.concatenate([q_start, q, q[-1:]], axis=0)


def ref_states(q: np.ndarray, q_start: np.ndarray, dt: float = DT):
    """(q_t, v_t, a_t) for t = 0..T of one sample (q [T, D], q_start [2, D])."""
    ext = extended(q, q_start)
    qt = ext[1:-1]
    v = (ext[2:] - ext[1:-1]) / dt
    a = (ext[2:] + ext[:-2] - 2.0 * ext[1:-1]) / dt**2
    return qt, v, a


def ref_torque(q: np.ndarray, q_start: np.ndarray, dt: float = DT) -> np.ndarray:
    model, data = ref_model()
    qt, v, a = ref_states(q, q_start, dt)
    return np.stack([pin.rnea(model, data, qi, vi, ai).copy() + ARMATURE * ai for qi, vi, ai in zip(qt, v, a)])


def ref_residuals(q: np.ndarray, q_start: np.ndarray, dt: float = DT) -> dict[str, np.ndarray]:
    """The three residual vectors of eqs. 7, 9, 10 for one sample, each [T+1, D]."""
    tau = ref_torque(q, q_start, dt)
    _, v, _ = ref_states(q, q_start, dt)
    return {
        "torque": tau / TAU_MAX,
        "torque_limit": ref_clip(np.abs(tau) / TAU_MAX, C_TAU),
        "velocity_limit": ref_clip(np.abs(v) / VEL_MAX, C_VEL),
    }


def ref_losses(q: np.ndarray, q_start: np.ndarray, dt: float = DT) -> dict[str, float]:
    return {k: 0.5 * float(np.sum(r**2)) for k, r in ref_residuals(q, q_start, dt).items()}


def kink_margin(q: np.ndarray, q_start: np.ndarray) -> float:
    """Distance of every clipped quantity from its kink c."""
    tau = ref_torque(q, q_start)
    _, v, _ = ref_states(q, q_start)
    return float(min(np.min(np.abs(np.abs(tau) / TAU_MAX - C_TAU)), np.min(np.abs(np.abs(v) / VEL_MAX - C_VEL))))


def limits_state(q: np.ndarray, q_start: np.ndarray) -> tuple[bool, bool]:
    res = ref_residuals(q, q_start)
    return bool(np.any(res["torque_limit"] > 0)), bool(np.any(res["velocity_limit"] > 0))


def trajectories(draw, fast: bool, batch: int, T: int, margin: float):
    q, q_start = draw(ur10_motions(batch, T, fast))
    assume(all(kink_margin(q[b], q_start[b]) > margin for b in range(batch)))
    for b in range(batch):
        tau_on, vel_on = limits_state(q[b], q_start[b])
        if fast:
            assume(tau_on and vel_on)
        else:
            assert not tau_on and not vel_on, "slow trajectories must keep every limit inactive"
    return q, q_start


@st.composite
def cases(draw, margin: float = 2e-3, max_batch: int = 3):
    fast = draw(st.booleans())
    T = draw(st.integers(3, 10))
    batch = draw(st.integers(1, max_batch))
    q, q_start = trajectories(draw, fast, batch, T, margin)
    return fast, q, q_start


# ---------------------------------------------------------------------------------------------
# Sanity of the reference itself
# ---------------------------------------------------------------------------------------------


def test_reference_model_matches_the_paper_robot():
    r = robot()
    assert r.dof == D
    np.testing.assert_array_equal(r.max_torque, TAU_MAX)
    np.testing.assert_allclose(r.max_velocity, VEL_MAX, rtol=1e-15)
    np.testing.assert_array_equal(r.armature, ARMATURE)


def test_reference_torque_of_a_rest_state_is_gravity():
    """At rest (q_{-1} = q_0 = q_1 = ... ) every torque is the gravity torque, with no armature part."""
    model, data = ref_model()
    q0 = np.array([0.3, -1.2, 1.0, -0.4, 0.7, 0.2])
    q = np.tile(q0, (4, 1))
    tau = ref_torque(q, np.stack([q0, q0]))
    gravity = pin.computeGeneralizedGravity(model, data, q0)
    np.testing.assert_allclose(tau, np.tile(gravity, (5, 1)), rtol=0, atol=1e-12)
    assert np.abs(gravity[1]) > 1.0  # the shoulder carries the arm


def test_reference_boundary_rules():
    """v_T = 0 (q_{T+1} = q_T); τ_0 uses q_{-1}; a_T = -v_{T-1}/Δt."""
    rng = np.random.default_rng(1)
    q, q_start = make_trajectory(rng, 5, fast=True)
    qt, v, a = ref_states(q, q_start)
    assert qt.shape == v.shape == a.shape == (6, D)
    np.testing.assert_array_equal(v[-1], 0.0)
    np.testing.assert_allclose(a[0], (q[0] + q_start[0] - 2 * q_start[1]) / DT**2)
    np.testing.assert_allclose(a[-1], -(q[-1] - q[-2]) / DT**2)


# ---------------------------------------------------------------------------------------------
# Forward losses
# ---------------------------------------------------------------------------------------------


def _layer(**kw) -> bandprec.DynamicsLayer:
    kw.setdefault("trust_region", None)  # the backward of eq. 15 itself; the step control: test_trust_region.py
    return bandprec.DynamicsLayer(robot(), dt=DT, **kw)


@SETTINGS
@given(cases(margin=1e-9))
def test_forward_losses_equal_reference(case):
    fast, q, q_start = case
    layer = _layer()
    q_out, losses = layer(torch.tensor(q), torch.tensor(q_start))
    assert set(losses) == set(NAMES)
    torch.testing.assert_close(q_out, torch.tensor(q), rtol=0, atol=0)
    for b in range(q.shape[0]):
        ref = ref_losses(q[b], q_start[b])
        for name in NAMES:
            got = float(losses[name][b])
            assert losses[name].shape == (q.shape[0],)
            assert got == pytest.approx(ref[name], rel=1e-10, abs=1e-300), name
        if fast:
            assert ref["torque_limit"] > 0 and ref["velocity_limit"] > 0
        else:
            assert ref["torque_limit"] == 0 and ref["velocity_limit"] == 0
            assert float(losses["torque_limit"][b]) == 0 and float(losses["velocity_limit"][b]) == 0
        assert ref["torque"] > 0


def test_forward_rest_start_form_equals_two_knot_form():
    rng = np.random.default_rng(7)
    q, q_start = make_trajectory(rng, 6, fast=True)
    rest = np.stack([q_start[1], q_start[1]])
    layer = _layer()
    _, a = layer(torch.tensor(q[None]), torch.tensor(q_start[1][None]))
    _, b = layer(torch.tensor(q[None]), torch.tensor(rest[None]))
    ref = ref_losses(q, rest)
    for name in NAMES:
        assert float(a[name][0]) == float(b[name][0])
        assert float(a[name][0]) == pytest.approx(ref[name], rel=1e-10, abs=1e-300)


def test_forward_respects_limit_fractions_and_dt():
    rng = np.random.default_rng(3)
    q, q_start = make_trajectory(rng, 5, fast=True)
    dt = 0.01
    layer = bandprec.DynamicsLayer(robot(), dt=dt, torque_limit_fraction=0.5, velocity_limit_fraction=0.3)
    _, losses = layer(torch.tensor(q[None]), torch.tensor(q_start[None]))
    tau = ref_torque(q, q_start, dt)
    _, v, _ = ref_states(q, q_start, dt)
    assert float(losses["torque"][0]) == pytest.approx(0.5 * np.sum((tau / TAU_MAX) ** 2), rel=1e-10)
    assert float(losses["torque_limit"][0]) == pytest.approx(
        0.5 * np.sum(ref_clip(np.abs(tau) / TAU_MAX, 0.5) ** 2), rel=1e-10)
    assert float(losses["velocity_limit"][0]) == pytest.approx(
        0.5 * np.sum(ref_clip(np.abs(v) / VEL_MAX, 0.3) ** 2), rel=1e-10)


# ---------------------------------------------------------------------------------------------
# Gradients of each term vs. finite differences of the reference loss
# ---------------------------------------------------------------------------------------------


def _plain_gradient(q: np.ndarray, q_start: np.ndarray, name: str) -> np.ndarray:
    layer = _layer(precondition=False)
    qt = torch.tensor(q, requires_grad=True)
    _, losses = layer(qt, torch.tensor(q_start))
    losses[name].sum().backward()
    return qt.grad.numpy()


@SETTINGS
@given(cases(margin=2e-3, max_batch=2), st.sampled_from(NAMES))
def test_term_gradient_equals_finite_differences(case, name):
    fast, q, q_start = case
    grad = _plain_gradient(q, q_start, name)
    assert grad.shape == q.shape
    for b in range(q.shape[0]):
        fd = central_fd(lambda x: ref_losses(x, q_start[b])[name], q[b])
        norm = np.linalg.norm(fd)
        if not fast and name != "torque":
            assert norm == 0.0
            np.testing.assert_array_equal(grad[b], 0.0)
            continue
        assert norm > 0
        err = np.abs(grad[b] - fd).max() / norm
        assert err < 1e-5, (name, err)
        # knot by knot, first and last knots included
        for t in (0, 1, q.shape[1] - 2, q.shape[1] - 1):
            assert np.abs(grad[b, t] - fd[t]).max() <= 1e-5 * norm


@pytest.mark.parametrize("fast", [True, False])
def test_term_gradients_near_the_boundaries_are_exercised(fast):
    """Fast start and stop: τ_0 and τ_T are large, so the first and last knots carry much gradient.
    Slow: the limit terms contribute exactly nothing."""
    rng = np.random.default_rng(11)
    for _ in range(50):
        q, q_start = make_trajectory(rng, 4, fast=fast)
        if kink_margin(q, q_start) > 2e-3 and all(limits_state(q, q_start)) == fast:
            break
    else:  # pragma: no cover
        pytest.fail("no suitable trajectory")
    for name in NAMES:
        grad = _plain_gradient(q[None], q_start[None], name)[0]
        fd = central_fd(lambda x: ref_losses(x, q_start)[name], q)
        if not fast and name != "torque":
            assert np.all(fd == 0) and np.all(grad == 0)
            continue
        assert np.abs(fd[0]).max() > 0 and np.abs(fd[-1]).max() > 0
        np.testing.assert_allclose(grad, fd, rtol=0, atol=1e-5 * np.linalg.norm(fd))


# ---------------------------------------------------------------------------------------------
# Per-term Jacobian blocks vs. finite differences of residual()
# ---------------------------------------------------------------------------------------------


def _dense(jac) -> np.ndarray:
    return jac.dense() if isinstance(jac, RowScaled) else np.asarray(jac)


def _fold_to_knots(jac: np.ndarray, offsets: tuple[int, ...], T: int) -> np.ndarray:
    """[B, T+1, m, S, D] window Jacobian → [B, T+1, m, T+2, D] over the knots -1..T (q_{T+k} = q_T)."""
    bsz, rows, m, slots, d = jac.shape
    out = np.zeros((bsz, rows, m, T + 2, d))
    for t in range(rows):
        for s in range(slots):
            knot = min(max(t + offsets[0] + s, -1), T)
            out[:, t, :, knot + 1] += jac[:, t, :, s]
    return out


def _all_knots(q: np.ndarray, q_start: np.ndarray) -> np.ndarray:
    return np.concatenate([q_start, q], axis=1)  # [B, T+2, D], knots -1..T


@SETTINGS
@given(cases(margin=2e-3, max_batch=2))
def test_term_jacobians_equal_finite_differences(case):
    fast, q, q_start = case
    bsz, T, _ = q.shape
    r = robot()
    terms = [TorqueEffort(), TorqueLimit(C_TAU), VelocityLimit(C_VEL)]
    ctx = ResidualContext(r, DT, q, q_start)
    assert ctx.knots == T + 1 and ctx.batch == bsz
    for term in terms:
        res = np.asarray(term.residual(ctx))
        assert res.shape == (bsz, T + 1, D)
        for b in range(bsz):
            np.testing.assert_allclose(res[b], ref_residuals(q[b], q_start[b])[term.name], rtol=1e-10, atol=1e-11)
        jac = _dense(term.jacobian(ctx))
        assert jac.shape == (bsz, T + 1, D, len(term.offsets), D)
        folded = _fold_to_knots(jac, term.offsets, T)

        # every perturbed copy of every sample as one batch of a single context (one RNEA call)
        x0 = _all_knots(q, q_start)  # [B, T+2, D]
        h = 1e-6
        n_var = (T + 2) * D
        pert = np.zeros((2, n_var, bsz, T + 2, D))
        for i, idx in enumerate(np.ndindex(T + 2, D)):
            pert[0, i, :] = x0
            pert[1, i, :] = x0
            pert[0, i, :, idx[0], idx[1]] += h
            pert[1, i, :, idx[0], idx[1]] -= h
        flat = pert.reshape(-1, T + 2, D)
        big = ResidualContext(r, DT, np.ascontiguousarray(flat[:, 2:]), np.ascontiguousarray(flat[:, :2]), threads=1)
        out = np.asarray(term.residual(big)).reshape(2, T + 2, D, bsz, T + 1, D)
        fd = ((out[0] - out[1]) / (2 * h)).transpose(2, 3, 4, 0, 1)  # [B, T+1, D(res), T+2, D]
        norm = np.linalg.norm(fd)
        if not fast and term.name != "torque":
            assert norm == 0.0
            np.testing.assert_array_equal(folded, 0.0)
            continue
        assert norm > 0
        err = np.abs(folded - fd).max() / norm
        assert err < 1e-6, (term.name, err)
        # interior rows (window knots all distinct): every slot individually
        lo, hi = term.offsets[0], term.offsets[-1]
        for t in range(max(0, -1 - lo), T + 1 - hi):
            for s in range(len(term.offsets)):
                knot = t + lo + s
                assert np.abs(jac[:, t, :, s] - fd[:, t, :, knot + 1]).max() <= 1e-6 * norm


def test_torque_jacobian_is_shared_by_effort_and_limit_terms():
    """Both torque terms scale one base; the velocity term's base is the constant difference map."""
    rng = np.random.default_rng(5)
    q, q_start = make_trajectory(rng, 4, fast=True)
    ctx = ResidualContext(robot(), DT, q[None], q_start[None])
    a, b = TorqueEffort().jacobian(ctx), TorqueLimit(C_TAU).jacobian(ctx)
    assert isinstance(a, RowScaled) and isinstance(b, RowScaled)
    assert a.base is b.base
    v = VelocityLimit(C_VEL).jacobian(ctx)
    expected = np.stack([-np.eye(D), np.eye(D)], axis=1) / DT
    np.testing.assert_allclose(np.broadcast_to(v.base, (1, 5, D, 2, D))[0, 2], expected, rtol=1e-15)
    # the limit term's rows are zero exactly where the limit is inactive
    tau = ref_torque(q, q_start)
    inactive = np.abs(tau) / TAU_MAX <= C_TAU
    assert inactive.any() and (~inactive).any()
    np.testing.assert_array_equal(b.dense()[0][inactive], 0.0)
    assert np.all(np.abs(b.dense()[0][~inactive]).reshape(int((~inactive).sum()), -1).max(axis=1) > 0)


def test_clip_derivative_is_zero_at_the_kink():
    x = np.array([0.5, 0.9, 0.9 + 1e-12, 1.5])
    np.testing.assert_array_equal(bandprec.residuals.clip(x, 0.9)[:2], 0.0)
    np.testing.assert_allclose(bandprec.residuals.clip_derivative(x, 0.9), [0.0, 0.0, 10.0, 10.0], rtol=1e-14, atol=0)
    np.testing.assert_allclose(bandprec.residuals.clip(np.array([1.5]), 0.9), ref_clip(np.array([1.5]), 0.9))


@st.composite
def rest_starts(draw):
    """q [1, T, D] and a start at rest [1, 2, D], T in 2..12, every knot anywhere in ±2 (one array drawn)."""
    raw = draw(arrays((1, draw(st.integers(2, 12)) + 1, D), -2.0, 2.0))
    return raw[:, 1:], np.repeat(raw[:, :1], 2, axis=1)


@settings(max_examples=10, deadline=None)
@given(motion=rest_starts(), knots=st.integers(1, 15))
def test_terminal_braking_is_the_last_velocities_and_its_gradient_is_exact(motion, knots):
    """r_t = v_t/q̇* on the last ``knots`` velocity knots (v_T ≡ 0 adds nothing); the layer's plain gradient of its
    loss equals central finite differences."""
    q, q_start = motion
    T = q.shape[1]
    term = bandprec.TerminalBraking(knots=knots)
    r = term.residual(ResidualContext(robot(), DT, q, q_start))
    v = (extended(q[0], q_start[0])[2:] - extended(q[0], q_start[0])[1:-1]) / DT  # v_0..v_T (knots 0..T+1)
    first = max(0, T - knots)
    # a velocity near zero is a difference of knots of order 1: its roundoff is absolute, not relative
    np.testing.assert_allclose(r[0, first:T], v[first:T] / VEL_MAX, rtol=1e-12, atol=1e-12)
    assert not r[0, :first].any() and not r[0, T:].any()
    layer = bandprec.DynamicsLayer(robot(), dt=DT, residuals=[term], precondition=False, trust_region=None)
    qt = torch.tensor(q, requires_grad=True)
    _, losses = layer(qt, torch.tensor(q_start))
    losses["terminal_braking"].sum().backward()

    def loss(x):
        return 0.5 * float((term.residual(ResidualContext(robot(), DT, x[None], q_start)) ** 2).sum())

    # the loss is quadratic in q, so central differences have no truncation error: a long step keeps rounding small
    np.testing.assert_allclose(qt.grad.numpy()[0], central_fd(loss, q[0], h=1e-3), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="knots must be a positive integer"):
        bandprec.TerminalBraking(knots=0)

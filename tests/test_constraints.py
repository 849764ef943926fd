"""Limits as constraints (bandprec.residuals.constraints) and the augmented Lagrangian of bandprec.solve.

The references are independent of the code: the constraint values from Pinocchio's RNEA and the knots
directly, the gradient of the augmented Lagrangian term ψ = μ/2 Σ max(0, g + λ/μ)² by central finite
differences, its Gauss–Newton block from a finite-difference Jacobian of the residual, as dense matrices.
"""

from __future__ import annotations

import warnings

import numpy as np
import pinocchio as pin
import pytest
import torch
from _strategies import arrays, floats
from _trajectories import ARMATURE, DT, TAU_MAX, VEL_MAX, D, ref_model
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.errors import ConvergenceWarning
from bandprec.layer.backward import Backward
from bandprec.linalg import band
from bandprec.model.robots import kinova, ur10
from bandprec.residuals.constraints import (
    PositionBound,
    TorqueBound,
    VelocityBound,
    default_bounds,
    model_key,
    next_shift,
    shift_key,
)

T = 4
ROBOT = ur10()


@st.composite
def instances(draw):
    """A short fast UR10 motion (limits active somewhere), non-negative shifts σ and penalties μ per bound."""
    q0 = draw(arrays((D,), -2.0, 2.0))
    steps = draw(arrays((T, D), -1.6, 1.6)) * VEL_MAX * DT
    q = q0 + np.cumsum(steps, axis=0)
    q_start = np.stack([q0, q0])
    shifts = draw(arrays((3, T + 1, D), 0.0, 0.3))
    mu = draw(st.lists(floats(0.5, 50.0), min_size=3, max_size=3))
    fraction = draw(floats(0.3, 1.0))
    return q[None], q_start[None], shifts[:, None], np.array(mu), fraction


def reference_constraints(q: np.ndarray, q_start: np.ndarray, fraction: float) -> list[np.ndarray]:
    """g of the torque, velocity and position bounds for one sample, [T+1, D] each, from Pinocchio itself."""
    model, data = ref_model()
    knots = np.concatenate([q_start, q, q[-1:]])  # q_{-1}, q_0, q_1..q_T, q_{T+1} = q_T
    torque, velocity, position = (np.full((T + 1, D), -np.inf) for _ in range(3))
    for t in range(T + 1):
        before, now, after = knots[t], knots[t + 1], knots[t + 2]
        v = (after - now) / DT
        a = (after - 2 * now + before) / DT**2
        tau = pin.rnea(model, data, now, v, a) + ARMATURE * a
        torque[t] = np.abs(tau) / (fraction * TAU_MAX) - 1
        velocity[t] = np.abs(v) / (fraction * VEL_MAX) - 1
        if t > 0:
            lo, hi = model.lowerPositionLimit, model.upperPositionLimit
            position[t] = np.abs(now - (lo + hi) / 2) / (fraction * (hi - lo) / 2) - 1
    return [torque, velocity, position]


def psi(spec: Backward, q: np.ndarray, q_start: np.ndarray, data: dict, mu: np.ndarray) -> float:
    """Σ_k μ_k ½‖r_k‖²: the augmented Lagrangian terms up to their constant, through the residuals alone."""
    res = spec.residuals(spec.context(q, q_start, data))
    return float(sum(m * 0.5 * np.sum(r**2) for m, r in zip(mu, res)))


@settings(max_examples=15, deadline=None)
@given(instances())
def test_bounds_equal_pinocchio_and_their_gradient_and_curvature_the_finite_differences(case):
    q, q_start, shifts, mu, fraction = case
    bounds = [TorqueBound(fraction), VelocityBound(fraction), PositionBound(fraction)]
    data = {shift_key(b.name): s for b, s in zip(bounds, shifts)}
    spec = Backward(ROBOT, DT, bounds, 0.0, "none", True, None, None)
    ctx = spec.context(q, q_start, data)
    # off the kinks of max(0, g + σ): there the residual's derivative jumps (the bounds take 0, as the clip of
    # eq. 8 does) and a central difference would give half of it (hypothesis finds |v| = q̇* exactly)
    kinks = [np.abs(b.constraint(ctx) + s) for b, s in zip(bounds, shifts)]
    assume(all(not (k[np.isfinite(k)] < 1e-4).any() for k in kinks))
    for b, ref in zip(bounds, reference_constraints(q[0], q_start[0], fraction)):
        got = b.constraint(ctx)[0]
        finite = np.isfinite(ref)
        np.testing.assert_array_equal(np.isfinite(got), finite)
        np.testing.assert_allclose(got[finite], ref[finite], rtol=1e-9, atol=1e-9)
    step = np.cos(np.arange(T * D)).reshape(q.shape) * 1e-2  # a fixed direction: the change of g along it
    for b in bounds:
        eps = 1e-5
        plus = b.constraint(spec.context(q + eps * step, q_start, data))
        minus = b.constraint(spec.context(q - eps * step, q_start, data))
        # rows with a limit, away from the kink of |·| at 0 (the ratio g + 1 stays clear of 0 on both sides)
        rows = np.isfinite(plus) & (np.minimum(plus, minus) > -1 + 1e-3)
        fd_change = (np.where(rows, plus, 0) - np.where(rows, minus, 0)) / (2 * eps)
        np.testing.assert_allclose(np.where(rows, b.change(ctx, step), 0.0), fd_change,
                                   atol=1e-6 * max(1.0, np.abs(fd_change).max()))
        assert (b.change(ctx, step)[~np.isfinite(plus)] == 0).all()
        mask = np.isfinite(b.constraint(ctx)) & (np.arange(D) % 2 == 0)  # a predicted active set: g + σ on its rows
        masked = spec.context(q, q_start, {**data, model_key(b.name): mask})
        np.testing.assert_allclose(b.residual(masked), np.where(mask, b.constraint(ctx) + data[shift_key(b.name)], 0.0))
        np.testing.assert_array_equal(b.jacobian(masked).scale != 0, mask & (b._jacobian(ctx).scale != 0))
    residuals = spec.residuals(ctx)
    for b, s, r in zip(bounds, shifts, residuals):  # r = max(0, g + σ) where the bound has rows
        g = b.constraint(ctx)
        np.testing.assert_allclose(r, np.where(np.isfinite(g), np.maximum(g + s, 0.0), 0.0))
    weights = mu[None]
    grad, _, ab, _ = spec.assemble(ctx, residuals, weights)
    n = T * D
    eps = 1e-6
    fd = np.zeros(n)
    jac = [np.zeros(((T + 1) * D, n)) for _ in bounds]
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        plus, minus = q + e.reshape(q.shape), q - e.reshape(q.shape)
        fd[i] = (psi(spec, plus, q_start, data, mu) - psi(spec, minus, q_start, data, mu)) / (2 * eps)
        rp = spec.residuals(spec.context(plus, q_start, data))
        rm = spec.residuals(spec.context(minus, q_start, data))
        for k in range(len(bounds)):
            jac[k][:, i] = ((rp[k] - rm[k]) / (2 * eps)).reshape(-1)
    scale = max(1.0, np.abs(fd).max())
    np.testing.assert_allclose(grad.reshape(-1), fd, atol=1e-5 * scale)
    dense_h = sum(m * j.T @ j for m, j in zip(mu, jac))
    h = band.band_to_dense(ab[:, :, : min(ab.shape[2], ab.shape[1])])[0]
    np.testing.assert_allclose(h, dense_h, atol=1e-4 * max(1.0, np.abs(dense_h).max()))


@settings(max_examples=30, deadline=None)
@given(arrays((5, 3), -2.0, 2.0), arrays((5, 3), 0.0, 3.0), floats(0.1, 1e3))
def test_the_shift_update_is_the_multiplier_step(g, multiplier, mu):
    """σ ← max(0, g + σ) with σ = λ/μ is λ ← max(0, λ + μg)."""
    np.testing.assert_allclose(mu * next_shift(g, multiplier / mu), np.maximum(multiplier + mu * g, 0.0), rtol=1e-12, atol=1e-12)


def test_continuous_joints_and_the_start_have_no_position_rows():
    robot = kinova()
    lower, upper = robot.position_limits
    continuous = [robot.joint_names.index(j) for j in robot.continuous_joints]
    assert np.isinf(lower[continuous]).all() and np.isinf(upper[continuous]).all()
    q = np.tile(np.array([0.0, 2.9, 1.3, 4.2, 1.4, 0.0]), (1, 3, 1)) + 50.0  # far beyond every finite range
    ctx = bandprec.ResidualContext(robot, DT, q, np.repeat(q[:, :1], 2, axis=1))
    g = PositionBound().constraint(ctx)
    assert np.isneginf(g[:, 0]).all()  # q_0 is the given start
    assert np.isneginf(g[:, 1:, continuous]).all()
    limited = [j for j in range(robot.dof) if j not in continuous]
    assert (g[:, 1:, limited] > 0).all()


KINOVA_START = np.array([0.0, 2.9, 1.3, 4.2, 1.4, 0.0])
KINOVA_TOOL = "j2s6s200_end_effector"


def _reach(target: np.ndarray, knots: int, robot: bandprec.Robot = ROBOT, start: np.ndarray | None = None,
           frame: str = "tool0", **kwargs):
    """A reach from rest to ``target`` [B, 3] at the last knot (UR10 by default)."""
    q0 = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0]) if start is None else start
    bsz = len(target)
    term = bandprec.FramePosition(frame, name="reach", time="t", target="p")
    data = {"t": np.full(bsz, knots * DT), "p": target}
    return bandprec.solve(
        robot, np.tile(q0, (bsz, knots, 1)), np.tile(q0, (bsz, 1)), dt=DT, data=data,
        residuals=[bandprec.TorqueEffort(), term], weights={"reach": 1e3}, **kwargs,
    )


@settings(max_examples=2, deadline=None)
@given(arrays((2, 3), -1.0, 1.0))
def test_the_solve_keeps_the_limits_that_the_unconstrained_optimum_breaks(u):
    """Random reaches of the Kinova (q̇* 36-48 °/s) too fast for its velocity limit: without constraints the
    optimum breaks it, with them the solve keeps every limit to its feasibility tolerance, and its report
    matches the plan."""
    robot = kinova()
    home = bandprec.Kinematics(robot).position(torch.tensor(KINOVA_START), KINOVA_TOOL).numpy()
    target = home + np.where(u < 0, -0.06, 0.06) + u * 0.04  # 6-10 cm along each axis
    knots = 30
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        free = _reach(target, knots, robot, KINOVA_START, KINOVA_TOOL, constraints=(), max_iterations=30)
        kept = _reach(target, knots, robot, KINOVA_START, KINOVA_TOOL, max_iterations=200, feasibility=1e-3)
    assert (free.limit_ratios["velocity"] > 1.05).all()
    ctx = bandprec.ResidualContext(robot, DT, kept.q, np.tile(KINOVA_START, (2, 2, 1)))
    ratios = bandprec.solver.limit_ratios(ctx)
    for k in ("torque", "velocity", "position"):
        np.testing.assert_allclose(kept.limit_ratios[k], ratios[k], rtol=1e-12)
    worst = np.max([ratios[k] for k in ("torque", "velocity", "position")], axis=0) - 1.0
    np.testing.assert_allclose(np.maximum(worst, 0.0), kept.violation, atol=1e-12)
    assert (kept.violation <= 1e-3).all()
    assert set(kept.multipliers) == {b.name for b in default_bounds()}
    assert all((m >= 0).all() for m in kept.multipliers.values())


def test_an_unconverged_solve_warns_and_says_why():
    target = np.array([[0.8, 0.3, 0.4]])
    with pytest.warns(ConvergenceWarning, match=r"1 of 1 instances did not converge \(1 iteration limit"):
        short = _reach(target, 20, max_iterations=2)
    assert list(short.reason) == ["iteration limit"] and not short.converged[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        done = _reach(target, 20, max_iterations=300)
    assert list(done.reason) == ["converged"] and done.converged[0]
    assert done.violation[0] <= 1e-3


def test_bad_constraint_arguments_are_refused_by_name():
    with pytest.raises(ValueError, match="TorqueBound fraction must lie in"):
        TorqueBound(1.5)
    q = np.zeros((1, 3, D))
    with pytest.raises(ValueError, match="constraints must be bandprec.residuals.constraints.Bound"):
        bandprec.solve(ROBOT, q, np.zeros((1, D)), dt=DT, constraints=[bandprec.TorqueLimit()])
    with pytest.raises(ValueError, match="feasibility must be a number in"):
        bandprec.solve(ROBOT, q, np.zeros((1, D)), dt=DT, feasibility=0.0)
    with pytest.raises(ValueError, match="penalties positive"):
        bandprec.solve(ROBOT, q, np.zeros((1, D)), dt=DT, weights={"velocity_bound": 0.0})
    ctx = bandprec.ResidualContext(ROBOT, DT, q, np.zeros((1, 2, D)), data={shift_key("torque_bound"): np.zeros((2, 2))})
    with pytest.raises(ValueError, match=r"data\['torque_bound_shift'\] must have shape \[1, 4, 6\]"):
        TorqueBound().residual(ctx)

"""Frame terms at a time (bandprec.residuals.frame_terms) on the real UR10 and Panda: residuals against the
torch kinematics, Jacobians against central finite differences, curvature-only terms in the layer,
and the per-instance solver (bandprec.solve) against a dense Newton reference.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
from _strategies import arrays
from hypothesis import given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.residuals import ResidualContext, stencil
from bandprec.residuals.frame_terms import time_knots

DT = 0.008
SETTINGS = settings(max_examples=10, deadline=None)


@functools.cache
def robot(name: str) -> bandprec.Robot:
    return getattr(bandprec.model.robots, name)()


FRAMES = {"ur10": "tool0", "panda": "panda_hand_tcp"}


def _terms(frame: str) -> list:
    return [
        bandprec.FramePosition(frame, name="p", time="t", target="x", scale=1.7),
        bandprec.FrameAxis(frame, name="a", time="t", target="x", target_scale=-0.5, axis=2),
        bandprec.FrameAxis(frame, name="ax", time="t", target="x", axis=0),
        bandprec.FrameVelocity(frame, name="v", time="t", target="x", target_scale=0.3),
    ]


def _case(seed: int, name: str, bsz: int, knots: int):
    rng = np.random.default_rng(seed)
    dof = robot(name).dof
    q = rng.uniform(-2.0, 2.0, (bsz, knots, dof))
    q_start = np.repeat(rng.uniform(-2.0, 2.0, (bsz, 1, dof)), 2, axis=1)
    t = rng.uniform(-0.01, (knots + 2) * DT, bsz)  # before the start and after the end too
    return q, q_start, {"t": t, "x": rng.normal(size=(bsz, 3))}


@st.composite
def cases(draw, bsz: int, knots: tuple[int, int]):
    """(robot name, q [B, T, D] in ±2, a start at rest [B, 2, D] in ±2, data: t in [−0.01, (T + 2) Δt] (before
    the start and after the end too) and x [B, 3] in ±3). Two arrays are drawn: the knots, and t with x."""
    name, knots = draw(st.sampled_from(["ur10", "panda"])), draw(st.integers(*knots))
    raw = draw(arrays((bsz, knots + 1, robot(name).dof), -2.0, 2.0))
    tx = draw(arrays((bsz, 4), -1.0, 1.0))
    lo, hi = -0.01, (knots + 2) * DT
    t = lo + (hi - lo) * 0.5 * (tx[:, 0] + 1.0)
    return name, raw[:, 1:], np.repeat(raw[:, :1], 2, axis=1), {"t": t, "x": 3.0 * tx[:, 1:]}


def _residual(term, name, q, q_start, data):
    return term.residual(ResidualContext(robot(name), DT, q, q_start, data=data))


@SETTINGS
@given(cases(2, (2, 8)))
def test_jacobians_equal_central_differences(case):
    name, q, q_start, data = case
    knots = q.shape[1]
    for term in _terms(FRAMES[name]):
        ctx = ResidualContext(robot(name), DT, q, q_start, data=data)
        free, _ = stencil.fold_boundary(term.jacobian(ctx), term.offsets)
        eps = 1e-6
        for b in range(2):
            for knot in range(knots):
                for j in range(q.shape[2]):
                    e = np.zeros_like(q)
                    e[b, knot, j] = eps
                    plus, minus = _residual(term, name, q + e, q_start, data), _residual(term, name, q - e, q_start, data)
                    fd = (plus - minus)[b] / (2 * eps)
                    analytic = np.zeros_like(fd)
                    for row in range(knots + 1):
                        for s, off in enumerate(term.offsets):
                            if row + off == knot + 1:  # slot s of row t is free knot t + off (unknown knot + 1)
                                analytic[row] += free[b, row, :, s, j]
                    np.testing.assert_allclose(analytic, fd, atol=2e-6 * max(1.0, np.abs(fd).max()), err_msg=term.name)


@SETTINGS
@given(cases(3, (2, 10)))
def test_residuals_equal_the_torch_kinematics(case):
    """The terms equal eqs. 16–18 computed with bandprec.Kinematics at q(t) (eq. 4) and q̇(t) (eq. 5)."""
    name, q, q_start, data = case
    knots = q.shape[1]
    kin = bandprec.Kinematics(robot(name))
    frame = FRAMES[name]
    k, frac = time_knots(data["t"], DT, knots)
    full = np.concatenate([q_start[:, 1:], q, q[:, -1:]], axis=1)  # knots 0..T+1
    rows = np.arange(3)
    lo, hi = full[rows, k], full[rows, k + 1]
    q_t = torch.tensor(lo + frac[:, None] * (hi - lo))
    p, rot = kin.placement(q_t, frame)
    v, _ = kin.velocity(q_t, torch.tensor((hi - lo) / DT), frame)
    x = data["x"]
    expected = {
        "p": 1.7 * (p.numpy() - x),
        "a": np.cross(rot[..., 2].numpy(), -0.5 * x),
        "ax": np.cross(rot[..., 0].numpy(), x),
        "v": v.numpy() - 0.3 * x,
    }
    for term in _terms(frame):
        r = _residual(term, name, q, q_start, data)
        np.testing.assert_allclose(r[rows, k], expected[term.name], rtol=1e-10, atol=1e-12)
        r[rows, k] = 0.0
        assert not r.any(), "only the row of the knot before t is non-zero"


def test_missing_or_misshapen_data_is_named():
    q, q_start, data = _case(0, "ur10", 2, 4)
    term = bandprec.FramePosition("tool0", name="reach", time="t", target="goal")
    with pytest.raises(ValueError, match=r"term 'reach' needs data\['goal'\]"):
        _residual(term, "ur10", q, q_start, data)
    with pytest.raises(ValueError, match=r"data\['x'\] must have shape \[2, 3\]"):
        _residual(bandprec.FramePosition("tool0", name="r", time="t", target="x"), "ur10", q, q_start,
                  {"t": data["t"], "x": np.ones((2, 4))})
    with pytest.raises(ValueError, match="has no frame 'nose'"):
        _residual(bandprec.FramePosition("nose", name="r", time="t", target="x"), "ur10", q, q_start, data)
    with pytest.raises(TypeError, match="frame must be a non-empty string"):
        bandprec.FramePosition("", name="r", time="t", target="x")


def test_curvature_only_term_changes_h_but_not_the_gradient_or_the_loss():
    """gradient=False: the loss output is 0, the layer's gradient without task curvature equals the
    plain one (fixed damping, no H⁻¹), and with preconditioning the term enters H."""
    q, q_start, data = _case(3, "ur10", 2, 6)
    term = bandprec.FramePosition("tool0", name="twin", time="t", target="x", gradient=False)
    terms = bandprec.default_residuals() + [term]

    def grad(**kw):
        layer = bandprec.DynamicsLayer(robot("ur10"), dt=DT, trust_region=None, **kw)
        qt = torch.tensor(q, requires_grad=True)
        q_out, losses = layer(qt, torch.tensor(q_start), data=data)
        if "residuals" in kw:  # the twin has a loss output, one per sample, and it is exactly 0
            assert "twin" in losses and losses["twin"].shape == (2,)
            np.testing.assert_array_equal(losses["twin"].detach().numpy(), 0.0)
        else:
            assert "twin" not in losses
        total = sum(losses.values()) + 7.0 * losses.get("twin", 0.0) + (q_out**2).sum()
        total.sum().backward()
        return qt.grad.numpy(), layer

    plain, _ = grad(precondition=False)
    plain_twin, layer = grad(precondition=False, residuals=terms)
    np.testing.assert_array_equal(plain, plain_twin)
    assert layer.curvature_only == ["twin"]
    pre, _ = grad()
    pre_twin, _ = grad(residuals=terms)
    assert np.abs(pre - pre_twin).max() > 1e-6 * np.abs(pre).max()


KNOTS, ALPHA = 12, 50.0


@functools.cache
def reach_problem():
    """The UR10 at rest, its tool to a target at the last knot: (start q0, kinematics, target, residual terms)."""
    kin = bandprec.Kinematics(robot("ur10"))
    q0 = torch.tensor([0.0, -1.2, 1.6, -1.97, -1.57, 0.0], dtype=torch.float64)
    target = kin.position(q0 + torch.tensor([0.3, 0.2, -0.2, 0.1, 0.2, 0.0], dtype=torch.float64), "tool0")
    terms = bandprec.default_residuals() + [
        bandprec.FramePosition("tool0", name="reach", time="t", target="p", scale=math.sqrt(2.0))
    ]
    return q0, kin, target, terms


def _solve_residual_form(init: np.ndarray) -> bandprec.Solution:
    q0, _, target, terms = reach_problem()
    bsz = len(init)
    data = {"t": np.full(bsz, KNOTS * DT), "p": np.repeat(target[None].numpy(), bsz, 0)}
    return bandprec.solve(robot("ur10"), init, q0.expand(bsz, 6).numpy(), dt=DT, residuals=terms,
                          weights={"reach": ALPHA}, data=data, tolerance=1e-14, max_iterations=500)


def test_solve_reaches_the_dense_newton_optimum():
    """bandprec.solve on a small reach problem is a stationary point and a minimum of the same loss in torch."""
    q0, kin, target, _ = reach_problem()
    sol = _solve_residual_form(q0.expand(1, KNOTS, 6).numpy().copy())
    assert sol.converged[0] and sol.loss[0] < sol.initial_loss[0]

    def f(x: torch.Tensor) -> torch.Tensor:  # the same loss in torch, differentiated by autograd
        layer = bandprec.DynamicsLayer(robot("ur10"), dt=DT, precondition=False)
        q_out, losses = layer(x, q0.expand(1, 6))
        return (losses["torque"] + losses["torque_limit"] + 5 * losses["velocity_limit"]
                + ALPHA * (kin.position(q_out[:, -1], "tool0") - target).square().sum(-1)).sum()

    x = torch.tensor(sol.q)
    g = torch.autograd.functional.jacobian(f, x).reshape(-1)
    assert float(g.norm()) < 1e-5 * (1 + float(torch.tensor(sol.loss).abs().max()))  # stationary
    rng = np.random.default_rng(0)  # and a minimum: f grows along random directions
    for _ in range(5):
        e = torch.tensor(rng.normal(size=x.shape)) * 1e-3
        assert float(f(x + e)) > sol.loss[0] and float(f(x - e)) > sol.loss[0]


def test_solve_with_a_torch_task_loss_learns_its_curvature():
    """The same problem with the target as a torch loss (secant curvature) reaches the same optimum."""
    q0, kin, target, _ = reach_problem()
    init = q0.expand(2, KNOTS, 6).numpy().copy()
    init[1] += 0.01  # a second, independent instance
    residual_form = _solve_residual_form(init)
    torch_form = bandprec.solve(
        robot("ur10"), init, q0.expand(2, 6).numpy(), dt=DT, tolerance=1e-14, max_iterations=500,
        task_loss=lambda q: ALPHA * (kin.position(q[:, -1], "tool0") - target).square().sum(-1),
    )
    np.testing.assert_allclose(torch_form.loss, residual_form.loss, rtol=1e-7)
    np.testing.assert_allclose(torch_form.q, residual_form.q, atol=1e-5)


def test_solve_rejects_bad_input():
    r = robot("ur10")
    q = np.zeros((1, 4, 6))
    with pytest.raises(ValueError, match=r"q must have shape \[B, T, 6\]"):
        bandprec.solve(r, np.zeros((1, 4, 5)), np.zeros((1, 6)), dt=DT)
    with pytest.raises(ValueError, match="q_start must have shape"):
        bandprec.solve(r, q, np.zeros((2, 6)), dt=DT)
    with pytest.raises(ValueError, match=r"weights for unknown terms \['reach'\]"):
        bandprec.solve(r, q, np.zeros((1, 6)), dt=DT, weights={"reach": 1.0})
    with pytest.raises(ValueError, match="curvature-only terms stand for a part of task_loss"):
        bandprec.solve(r, q, np.zeros((1, 6)), dt=DT, residuals=bandprec.default_residuals()
                       + [bandprec.FramePosition("tool0", name="p", time="t", target="x", gradient=False)])

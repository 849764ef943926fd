"""Extreme finite values (issue 15): ``Catcher.plan`` and ``DynamicsLayer`` on numbers from the whole float64 range
(±1.8e308, subnormals, ±0), mixed into typical inputs, in valid shapes.

* ``Catcher.plan`` returns a plan, or raises a ValueError with a clear message. In the plan every throw that is not
  ok has a reason, every ok one is served and within the tolerance, every served one has finite numbers, every
  other one rests at the start; the trajectories are finite everywhere. No RuntimeWarning (an overflow) escapes.
* ``DynamicsLayer``'s forward gives finite losses, its backward finite gradients (of q and, with
  ``start_gradient="exact"``, of q_start); or either raises ValueError, FloatingPointError or a bandprec error
  with a message. Never another exception, never a silent NaN or infinity.

Examples per test: 50 (plan) and 20 (layer) times the hypothesis profile's (tests/conftest.py; ``make fuzz`` for many more).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from _fuzz import examples
from _trajectories import DT, make_trajectory
from hypothesis import event, given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.errors import BandprecError

SETTINGS = settings(max_examples=examples(20), deadline=None)
PLAN_SETTINGS = settings(SETTINGS, max_examples=examples(50))  # a plan takes milliseconds

#: every finite float64: ±1.8e308, subnormals, ±0 (hypothesis favours the edges)
FINITE = st.floats(allow_nan=False, allow_infinity=False)
EDGES = st.sampled_from([0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1e-300, 1e-8, 1e8, 1e150, 1e300,
                         1e308, -1e308, 1.7976931348623157e308, -1.7976931348623157e308])
CLEAR = (ValueError, FloatingPointError, BandprecError)


def _values(typical: st.SearchStrategy[float]) -> st.SearchStrategy[float]:
    return st.one_of(typical, FINITE, EDGES)


def _mix(draw: st.DrawFn, base: np.ndarray, values: st.SearchStrategy[float]) -> np.ndarray:
    """``base`` with a few of its entries (or, sometimes, all) replaced by drawn values, or scaled by one."""
    out = np.array(base, dtype=np.float64)
    flat = out.reshape(-1)
    how = draw(st.sampled_from(["typical", "some", "some", "scaled", "all"]))
    if how == "some":
        for i in draw(st.sets(st.integers(0, flat.size - 1), min_size=1, max_size=4)):
            flat[i] = draw(values)
    elif how == "scaled":
        with np.errstate(over="ignore", under="ignore"):
            flat *= draw(EDGES)
        flat[~np.isfinite(flat)] = np.copysign(1.7976931348623157e308, flat[~np.isfinite(flat)])
    elif how == "all":
        flat[:] = [draw(values) for _ in range(flat.size)]
    return out


# -- Catcher.plan ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def catcher():
    planner = pytest.importorskip("bandprec_catching.plan.planner")
    try:
        return planner.Catcher.load()
    except bandprec.errors.CheckpointError as exc:
        pytest.skip(str(exc))


@st.composite
def throws(draw: st.DrawFn) -> np.ndarray:
    """[N, 6] throws (p0, v0): sampled ones, some of their numbers extreme."""
    from bandprec_catching import sample_throws

    n = draw(st.integers(1, 4))
    base = sample_throws(n, torch.Generator().manual_seed(draw(st.integers(0, 2**16)))).numpy()
    return np.stack([_mix(draw, row, _values(st.floats(-20.0, 20.0))) for row in base])


@PLAN_SETTINGS
@given(data=throws(), refine=st.sampled_from([True, False, "none", "kinematic", "network", "both"]),
       tolerance=st.one_of(st.just(0.020), st.sampled_from([0.0, 5e-324, 1e-3, 1.0, 1e308])))
def test_plan_of_extreme_throws_is_a_plan_or_a_clear_error(catcher, data, refine, tolerance):
    p0, v0 = data[:, :3], data[:, 3:]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # an overflow inside the planner is a defect, not a warning
        try:
            plan = catcher.plan(p0, v0, refine=refine, tolerance=tolerance)
        except ValueError as exc:
            assert any(word in str(exc) for word in ("p0", "v0", "tolerance", "refine")), exc
            return
    n, knots, dof = len(p0), catcher.task.knots, len(plan.q_start)
    event(f"{int(plan.served.sum())} of {n} throws served, {int(plan.ok.sum())} ok")
    assert plan.q.shape == (n, knots, dof) and plan.ok.shape == plan.served.shape == plan.reason.shape == (n,)
    assert np.isfinite(plan.q).all() and np.isfinite(plan.q_start).all()
    for i in range(n):
        if plan.ok[i]:
            assert plan.served[i] and plan.reason[i] == "" and plan.catch_error[i] <= tolerance
        else:
            assert plan.reason[i], f"throw {i} is not ok without a reason"
        if plan.served[i]:
            for array in (plan.t_catch[i], plan.p_catch[i], plan.v_catch[i], plan.catch_error[i]):
                assert np.isfinite(array).all(), f"served throw {i} has non-finite numbers"
            assert plan.t_catch[i] > 0
        else:
            assert not plan.ok[i]
            np.testing.assert_array_equal(plan.q[i], np.broadcast_to(plan.q_start, (knots, dof)))
            assert plan.t_catch[i] == 0 and not plan.p_catch[i].any() and not plan.v_catch[i].any()
    if n > 1:  # whether a throw is served is its own business, not its batch's
        alone = catcher.plan(p0[:1], v0[:1], refine=refine, tolerance=tolerance)
        assert alone.served[0] == plan.served[0]


# -- DynamicsLayer ---------------------------------------------------------------------------------------------------


@st.composite
def layer_inputs(draw: st.DrawFn) -> dict:
    bsz, knots = draw(st.integers(1, 3)), draw(st.integers(2, 5))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    motions = [make_trajectory(rng, knots, fast=draw(st.booleans())) for _ in range(bsz)]
    angles = _values(st.floats(-7.0, 7.0))
    q = _mix(draw, np.stack([m[0] for m in motions]), angles)
    start = np.stack([m[1] for m in motions])
    start = _mix(draw, start if draw(st.booleans()) else start[:, 1], angles)
    weight = st.one_of(st.floats(0.0, 100.0), FINITE.map(abs), EDGES.map(abs))
    return {
        "q": q, "q_start": start, "weights": [draw(weight) for _ in range(3)], "task": draw(_values(st.floats(-50.0, 50.0))),
        "trust_region": draw(st.booleans()), "damping": draw(st.sampled_from([0.0, 1e-300, 1.0, 1e300])),
        "precondition": draw(st.booleans()), "start_gradient": draw(st.sampled_from(["none", "exact"])),
    }


def _clear(exc: BaseException) -> None:
    assert isinstance(exc, CLEAR) and str(exc).strip(), f"not a clear error: {type(exc).__name__}: {exc}"


@SETTINGS
@given(case=layer_inputs())
def test_dynamics_layer_gives_finite_losses_and_gradients_or_a_clear_error(case):
    layer = bandprec.DynamicsLayer(
        bandprec.model.robots.ur10(), dt=DT, damping=case["damping"], precondition=case["precondition"],
        start_gradient=case["start_gradient"], trust_region=bandprec.TrustRegion() if case["trust_region"] else None,
    )
    q = torch.tensor(case["q"], requires_grad=True)
    q_start = torch.tensor(case["q_start"], requires_grad=case["start_gradient"] == "exact")
    try:
        q_out, losses = layer(q, q_start)
    except Exception as exc:
        _clear(exc)
        return
    assert torch.equal(q_out, q)
    for name, loss in losses.items():
        assert torch.isfinite(loss).all(), f"forward: the {name} loss is {loss.tolist()} for finite input"
    total = sum(w * losses[k].sum() for w, k in zip(case["weights"], layer.names)) + (case["task"] * q_out).sum()
    try:
        total.backward()
    except Exception as exc:
        _clear(exc)
        return
    assert torch.isfinite(q.grad).all(), "backward: a non-finite gradient of q"
    if q_start.requires_grad:
        assert q_start.grad is None or torch.isfinite(q_start.grad).all(), "backward: a non-finite gradient of q_start"


# -- what the suite found (issue 15) ---------------------------------------------------------------------------------


def _ur10_layer(**kw) -> bandprec.DynamicsLayer:
    return bandprec.DynamicsLayer(bandprec.model.robots.ur10(), dt=DT, **kw)


def test_dynamics_that_overflow_raise_floating_point_error_not_nan():
    """Finite input so far out that the dynamics overflow: the forward returned losses of inf, the backward a NaN
    gradient or a ZeroDivisionError (the trust region's Newton step on a curvature that underflowed to 0)."""
    at_rest = torch.zeros(1, 6, dtype=torch.float64)
    with pytest.raises(FloatingPointError, match=r"the 'torque' loss of batch element 0 is (inf|nan): its numbers overflow"):
        _ur10_layer()(torch.full((1, 3, 6), 1e200, dtype=torch.float64), at_rest)
    q = torch.full((1, 3, 6), 1e50, dtype=torch.float64, requires_grad=True)
    q_out, losses = _ur10_layer()(q, at_rest)
    try:
        (sum(v.sum() for v in losses.values()) + q_out.sum()).backward()
    except (ValueError, FloatingPointError) as exc:
        assert "not finite" in str(exc)
    else:
        assert torch.isfinite(q.grad).all()
    rng = np.random.default_rng(0)
    q = torch.tensor(make_trajectory(rng, 2, fast=False)[0][None], requires_grad=True)
    q_out, losses = _ur10_layer(trust_region=None)(q, q[:, 0].detach())
    with pytest.raises(FloatingPointError, match="the gradient of batch element 0 is not finite"):
        (9.0 * losses["torque"].sum() + 9.5e307 * q_out.sum()).backward()


def test_a_trajectory_whose_dynamics_overflow_stops_training_as_a_divergence(tmp_path, monkeypatch):
    from _toy import Toy, ToyNet

    from bandprec.errors import DivergenceError
    from bandprec.training import train as tr

    bandprec.register_task("toy", Toy)
    calls = {"n": 0}
    forward = ToyNet.forward

    def runaway(self, x):
        calls["n"] += 1
        trajectory = forward(self, x)
        return bandprec.Trajectory(trajectory.q * 1e200, trajectory.q_start) if calls["n"] >= 3 else trajectory

    monkeypatch.setattr(ToyNet, "forward", runaway)
    with pytest.raises(DivergenceError, match=r"training diverged at step 3: the 'torque' loss .* is (inf|nan).*holds step 1.*"
                       r"--resume --lr 1e-05"):
        tr.train(tr.resolve_config({"task": "toy", "steps": 6, "checkpoint_every": 1}), tmp_path / "run", progress=False)

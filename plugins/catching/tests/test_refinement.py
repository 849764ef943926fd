"""The a-posteriori refinements (Sec. 5.5): the paper's network pass and our kinematic correction, on the real UR10 scene."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch
from bandprec_catching import START, Catching, sample_throws
from bandprec_catching.evaluation import catch_error
from bandprec_catching.loss import at_time
from bandprec_catching.plan.planner import Catcher
from bandprec_catching.plan.refinement import (
    _catch_configuration,
    catch_distance,
    kinematic_correction,
    network_refinement,
    refine,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from bandprec import Trajectory

TASK = Catching(knots=60)
GEOMETRY = TASK.geometry


def _trajectory(seed: int, offset: np.ndarray, t_catch: float) -> Trajectory:
    """A smooth random motion away from START, and a catch point ``offset`` from where it passes at t_catch."""
    rng = np.random.default_rng(seed)
    knots = np.arange(1, TASK.knots + 1)[:, None] / TASK.knots
    amplitude, phase = rng.uniform(-0.4, 0.4, 6), rng.uniform(0, np.pi, 6)
    q = np.asarray(START) + amplitude * (np.sin(np.pi * knots + phase) - np.sin(phase))
    traj = Trajectory(torch.from_numpy(q[None]), torch.tensor([START], dtype=torch.float64), {})
    t = torch.tensor([t_catch], dtype=torch.float64)
    qc, _ = at_time(traj.q, traj.q_start, t, TASK.dt)
    p = TASK.kinematics.position(qc, TASK.frame) + torch.from_numpy(offset)[None]
    traj.extras.update(t_catch=t, p_catch=p)
    return traj


def _axis(q: np.ndarray) -> np.ndarray:
    model, data = TASK.robot.model, TASK.robot.model.createData()
    pin.framesForwardKinematics(model, data, q)
    return data.oMf[TASK.frame].rotation[:, 2].copy()


@settings(max_examples=25, deadline=None)
@given(
    st.integers(0, 10_000),
    st.tuples(*[st.floats(-0.04, 0.04)] * 3),
    st.floats(0.1, 0.4),  # the catch between knots 12 and 50 of 60
)
def test_kinematic_correction_puts_the_ball_centre_on_the_catch_point(seed, offset, t_catch):
    traj = _trajectory(seed, np.array(offset), t_catch)
    fixed = kinematic_correction(GEOMETRY, traj)
    assert catch_error(GEOMETRY, fixed).item() < 1e-6  # from up to 69 mm off
    t = traj.extras["t_catch"]
    qc0, qd0 = at_time(traj.q, traj.q_start, t, TASK.dt)
    qc1, qd1 = at_time(fixed.q, fixed.q_start, t, TASK.dt)
    # the bat axis at the catch and the joint velocity there are kept; the bat does not spin
    assert np.arccos(np.clip(_axis(qc0[0].numpy()) @ _axis(qc1[0].numpy()), -1, 1)) < 1e-6
    torch.testing.assert_close(qd1, qd0, rtol=0, atol=1e-9)
    shift = (fixed.q - traj.q)[0].numpy()
    assert np.abs(shift[:, 5]).max() < 1e-4
    # from the knot before the catch on, the tail is shifted rigidly; before it the shift ramps up from 0
    last = int(np.floor(t_catch / TASK.dt))
    np.testing.assert_allclose(shift[last - 1 :], np.broadcast_to(shift[-1], shift[last - 1 :].shape), atol=1e-12)
    assert np.abs(shift[0]).max() <= 10 / last**3 * np.abs(shift[-1]).max() + 1e-15
    # the ramp adds no jump: the largest change of the shift's velocity between knots is small
    ramp_acc = np.diff(shift, n=2, axis=0, prepend=0, append=shift[-1:]) / TASK.dt**2
    assert np.abs(ramp_acc).max() <= 6 * np.abs(shift[-1]).max() / (last * TASK.dt) ** 2 + 1e-9


def test_kinematic_correction_keeps_the_start_and_extras_and_does_not_touch_its_input():
    traj = _trajectory(3, np.array([0.02, -0.01, 0.015]), 0.3)
    before = traj.q.clone()
    fixed = kinematic_correction(GEOMETRY, traj)
    torch.testing.assert_close(traj.q, before, rtol=0, atol=0)
    assert fixed.q_start is traj.q_start and fixed.extras.keys() == traj.extras.keys() | {"refined", "catch_error"}
    torch.testing.assert_close(fixed.extras["catch_error"], catch_error(GEOMETRY, fixed), rtol=0, atol=1e-12)
    with torch.no_grad():  # an untrained model rests at START: the correction moves it onto the ball
        model = TASK.build_model()
        throws = sample_throws(5, torch.Generator().manual_seed(2))
        plain = model(throws)
        assert (catch_error(GEOMETRY, plain) > 0.01).all()
        assert (catch_error(GEOMETRY, refine(GEOMETRY, model, throws, "kinematic")) < 1e-6).all()
        # the paper's refinement with zero output weights changes nothing: the network ignores its input
        torch.testing.assert_close(network_refinement(GEOMETRY, model, throws, 2).q, plain.q)


def test_refine_and_plan_refuse_unknown_methods():
    model = TASK.build_model()
    throws = sample_throws(2, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="kinematic"):
        refine(GEOMETRY, model, throws, "newton")
    catcher = Catcher(TASK, model)
    with pytest.raises(ValueError, match="refine must be"):
        catcher.plan(throws[:, :3].numpy(), throws[:, 3:].numpy(), refine="newton")
    plans = {m: catcher.plan(throws[:, :3].numpy(), throws[:, 3:].numpy(), refine=m) for m in ("none", "kinematic", "both")}
    np.testing.assert_array_equal(catcher.plan(throws[:, :3].numpy(), throws[:, 3:].numpy(), refine=True).q, plans["kinematic"].q)
    np.testing.assert_array_equal(catcher.plan(throws[:, :3].numpy(), throws[:, 3:].numpy(), refine=False).q, plans["none"].q)
    for m in ("kinematic", "both"):
        assert (catch_error(GEOMETRY, plans[m].trajectory()) < 1e-6).all() and plans[m].refined.all()
    assert plans["none"].refined is None


@settings(max_examples=30, deadline=None)
@given(st.floats(-0.01, 0.5), st.integers(0, 1000))
def test_the_numpy_catch_configuration_agrees_with_at_time(t, seed):
    rng = np.random.default_rng(seed)
    q, start = rng.normal(size=(2, TASK.knots, 6)), rng.normal(size=(2, 6))
    times = np.array([t, 0.5 * t])
    qc, k = _catch_configuration(q, start, times, TASK.dt)
    ref, _ = at_time(torch.from_numpy(q), torch.from_numpy(start), torch.from_numpy(times), TASK.dt)
    np.testing.assert_allclose(qc, ref.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(k, np.clip(np.floor(times / TASK.dt), 0, TASK.knots))


def test_unreachable_catch_points_keep_the_network_plan():
    traj = _trajectory(4, np.zeros(3), 0.3)
    far = traj.extras["p_catch"] + torch.tensor([[3.0, 0.0, 0.0]], dtype=torch.float64)  # 3 m beyond the reach
    both = Trajectory(traj.q.expand(2, -1, -1), traj.q_start.expand(2, -1),
                      {"t_catch": traj.extras["t_catch"].expand(2), "p_catch": torch.cat([traj.extras["p_catch"] + 0.02, far])})
    fixed = kinematic_correction(GEOMETRY, both)
    assert fixed.extras["refined"].tolist() == [True, False]
    torch.testing.assert_close(fixed.extras["catch_error"], catch_error(GEOMETRY, fixed), rtol=0, atol=1e-12)
    torch.testing.assert_close(fixed.q[1], both.q[1], rtol=0, atol=0)
    assert catch_error(GEOMETRY, fixed)[0].item() < 1e-6


def test_the_refinements_take_the_task_or_its_geometry_alike():
    """A task passes for its :class:`CatchGeometry` (the task's own objects, frozen)."""
    geometry = TASK.geometry
    assert (geometry.robot, geometry.kinematics, geometry.frame) == (TASK.robot, TASK.kinematics, TASK.frame)
    assert (geometry.dt, geometry.knots, geometry.scene) == (TASK.dt, TASK.knots, TASK.scene)
    with pytest.raises(AttributeError):
        geometry.dt = 0.01
    traj = _trajectory(5, np.array([0.01, 0.02, -0.01]), 0.25)
    for fn in (kinematic_correction, catch_distance, catch_error):
        a, b = fn(TASK, traj), fn(GEOMETRY, traj)
        np.testing.assert_array_equal(getattr(a, "q", a), getattr(b, "q", b))
    with torch.no_grad():
        model = TASK.build_model()
        throws = sample_throws(3, torch.Generator().manual_seed(4))
        for method in ("network", "both"):
            torch.testing.assert_close(refine(TASK, model, throws, method).q, refine(GEOMETRY, model, throws, method).q,
                                       rtol=0, atol=0)

"""The via-point plugin: registration, inputs, the loss terms against Pinocchio, the curvature twins, the test set
and metrics, a short run whose loss falls, per-instance optima from instance_problem, and option errors."""

from __future__ import annotations

import csv
import functools
import math
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch
from bandprec_via_point import ARMS, ViaPoint, position_limit_ratios
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import bandprec
from bandprec.residuals import ResidualContext
from bandprec.training import train as tr

if "via_point" not in bandprec.available_tasks():  # run from a checkout: the entry point is not installed
    bandprec.register_task("via_point", ViaPoint)

SETTINGS = settings(max_examples=8, deadline=None)
unit = st.floats(0.0, 1.0, allow_nan=False, allow_infinity=False)


def task(robot: str = "ur10", knots: int = 10, via_quarters: int | None = None, **options) -> ViaPoint:
    """A small task (made once per arguments); ``via_quarters``: t1 in quarters of a knot (None: mid-time)."""
    return _task(robot, knots, via_quarters, tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in options.items()))


@functools.cache
def _task(robot: str, knots: int, via_quarters: int | None, options: tuple) -> ViaPoint:
    via = None if via_quarters is None else via_quarters * 0.008 / 4
    extra = {k: list(v) if isinstance(v, tuple) else v for k, v in options}
    return ViaPoint(robot=robot, knots=knots, via_time=via, hidden=16, **extra)


def test_registered_and_declared_as_an_entry_point():
    assert isinstance(bandprec.load_task("via_point"), ViaPoint)
    meta = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert meta["project"]["name"] == "bandprec-via-point"
    assert meta["project"]["entry-points"]["bandprec.tasks"] == {"via_point": "bandprec_via_point:ViaPoint"}


@SETTINGS
@given(robot=st.sampled_from(sorted(ARMS)), seed=st.integers(0, 2**31 - 1), margin=st.sampled_from([0.0, 0.1, 0.3]))
def test_samples_are_seeded_and_inside_the_boxes(robot, seed, margin):
    t = task(robot, sample_margin=margin)
    a, b = t.sample(256, torch.Generator().manual_seed(seed)), t.sample(256, torch.Generator().manual_seed(seed))
    assert torch.equal(a, b) and a.shape == (256, 6) and a.dtype == torch.float64
    boxes = ARMS[robot].via_box + ARMS[robot].goal_box
    for k, (lo, hi) in enumerate(boxes):
        pad = margin * (hi - lo)
        assert (a[:, k] >= lo - pad).all() and (a[:, k] <= hi + pad).all()


@pytest.mark.parametrize("grid", [[1, 1], [3, 2], [2, 3]])
def test_the_test_grid_spans_both_boxes(grid):
    t = task("panda", test_grid=grid)
    x = t.test_inputs()
    n, m = grid
    assert x.shape == (n**3 * m**3, 6) and len(torch.unique(x, dim=0)) == len(x)
    boxes = ARMS["panda"].via_box + ARMS["panda"].goal_box
    for k, (lo, hi) in enumerate(boxes):
        assert (x[:, k] >= lo - 1e-12).all() and (x[:, k] <= hi + 1e-12).all()
        if (n if k < 3 else m) > 1:  # the faces are on the grid
            assert math.isclose(float(x[:, k].min()), lo) and math.isclose(float(x[:, k].max()), hi)


@SETTINGS
@given(
    robot=st.sampled_from(sorted(ARMS)), knots=st.integers(2, 12), via=unit, u=arrays(np.float64, (2, 6), elements=unit),
    dq=arrays(np.float64, (2, 13, 7), elements=st.floats(-0.5, 0.5)),
)
def test_loss_terms_equal_pinocchio_at_the_interpolated_configuration(robot, knots, via, u, dq):
    """"via" is ‖f(q(t1)) − p1‖² with q(t1) linear between the knots around t1 (eq. 4), "goal" ‖f(q_T) − p2‖²."""
    quarters = min(max(1, round(via * 4 * knots)), 4 * knots - 1)  # t1 inside (0, T·Δt), often between knots
    t = task(robot, knots, quarters)
    dof = t.robot.dof
    q = t.start + torch.tensor(dq[:, 1 : knots + 1, :dof])
    start = t.start + torch.tensor(dq[:, 0, :dof])  # terms read the start from q_start
    inputs = t.sample_low + torch.tensor(u) * (t.sample_high - t.sample_low)
    terms = t.loss_terms(inputs, bandprec.Trajectory(q, start), q)
    assert set(terms) == {"via", "goal"} and all(v.shape == (2,) for v in terms.values())

    model, data = t.robot.model, t.robot.model.createData()
    fid = model.getFrameId(t.frame_name)
    s = quarters / 4  # t1/Δt
    k, frac = math.floor(s), s - math.floor(s)
    for b in range(2):
        knots_b = np.concatenate([start[b : b + 1].numpy(), q[b].numpy(), q[b, -1:].numpy()])  # q_0..q_T+1
        expected = {}
        for name, config, target in (
            ("via", knots_b[k] + frac * (knots_b[k + 1] - knots_b[k]), inputs[b, :3]),
            ("goal", knots_b[knots], inputs[b, 3:]),
        ):
            pin.forwardKinematics(model, data, config)
            pin.updateFramePlacements(model, data)
            expected[name] = float(np.square(data.oMf[fid].translation - target.numpy()).sum())
        for name in ("via", "goal"):
            assert math.isclose(float(terms[name][b]), expected[name], rel_tol=1e-9, abs_tol=1e-12), name


def test_curvature_twins_read_the_model_extras_and_match_the_terms():
    t = task("ur10", 12, 23)  # t1 = 5.75 knots: between knots 5 and 6
    inputs = t.sample(3, torch.Generator().manual_seed(1))
    traj = t.build_model()(inputs)
    braking, *twins = t.task_residuals()
    assert isinstance(braking, bandprec.TerminalBraking) and braking.knots == 12  # 25, at most all knots
    assert [tw.name for tw in twins] == ["via_curvature", "goal_curvature"] and not any(tw.gradient for tw in twins)
    assert {tw.time for tw in twins} | {tw.target for tw in twins} <= set(traj.extras)
    weights = t.schedule().weights(1)
    assert set(weights) == {"torque", "torque_limit", "velocity_limit", "terminal_braking", "via", "goal",
                            "via_curvature", "goal_curvature"}
    assert weights["via_curvature"] == weights["via"] == t.options["position_weight"]
    # each twin's ½‖r‖² (scale √2) at the model's trajectory is its term: the same point at the same time
    q = traj.q.detach() + 0.05 * torch.randn(traj.q.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    terms = t.loss_terms(inputs, traj, q)
    data = {k: v.detach().numpy() for k, v in traj.extras.items()}
    ctx = ResidualContext(t.robot, t.dt, q.numpy(), np.repeat(traj.q_start.detach().numpy()[:, None], 2, 1), data=data)
    for tw, name in zip(twins, ("via", "goal")):
        assert tw.time == f"t_{name}" and tw.target == name
        np.testing.assert_allclose(0.5 * np.square(tw.residual(ctx)).sum((1, 2)), terms[name].numpy(), rtol=1e-10)
    assert ViaPoint(knots=12, task_curvature=False, braking_knots=0).task_residuals() == []


def test_the_untrained_model_rests_at_the_start_and_its_metrics():
    t = task("kinova", 10, test_grid=[2, 1])
    model = t.build_model()
    x = t.test_inputs()
    traj = model(x)
    assert traj.q.shape == (8, 10, 6) and traj.q_start.shape == (8, 6)
    torch.testing.assert_close(traj.q.detach(), t.start.expand(8, 10, 6))
    m = t.evaluate(model, x)
    assert m["test_inputs"] == 8 and m["end_velocity_max"] == 0
    for limit in ("torque", "velocity", "position"):
        assert m[f"{limit}_limit_exceeded"] == 0 and 0 <= m[f"max_{limit}_ratio"] < 1
    for name in ("via", "goal"):
        assert 0 < m[f"{name}_error_mean_mm"] <= m[f"{name}_error_p95_mm"] <= m[f"{name}_error_max_mm"]


def test_position_limit_ratios_skip_continuous_joints():
    kinova = task("kinova").robot
    q = np.zeros((2, 3, 6))
    q[0, 1, 0] = 100.0  # a continuous joint: no limit
    q[1, 2, 1] = 0.0  # joint 2, limits [0.82, 5.46]: below its lower limit
    ratios = position_limit_ratios(kinova, q)
    low, high = kinova.model.lowerPositionLimit[1], kinova.model.upperPositionLimit[1]
    expected = abs(0.0 - (low + high) / 2) / ((high - low) / 2)
    assert ratios[1] == pytest.approx(expected) and ratios[1] > 1 and ratios[0] == ratios[1]


def test_short_run_reduces_the_loss(tmp_path):
    """30 steps on a small problem (0.24 s: too short to reach the boxes) lower the task loss on the test set."""
    config = tr.resolve_config({"task": "via_point", "steps": 30, "workers": 0, "lr": 0.03, "batch_size": 8,
                                "task_options": {"knots": 30, "hidden": 32, "test_grid": [2, 1]}})
    tr.train(config, tmp_path / "run", progress=False)
    with open(tmp_path / "run" / "log.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 30
    _config, t, model = tr.load_run(tmp_path / "run")
    x = t.test_inputs()

    def loss(m):
        with torch.no_grad():
            traj = m(x)
            return float(sum(v.mean() for v in t.loss_terms(x, traj, traj.q).values()))

    before, after = loss(t.build_model()), loss(model)
    assert after < 0.7 * before, (before, after)
    errors_before, errors_after = t.evaluate(t.build_model(), x), t.evaluate(model, x)
    for name in ("via", "goal"):
        assert errors_after[f"{name}_error_mean_mm"] < errors_before[f"{name}_error_mean_mm"]


def test_instance_problem_solves_to_a_few_millimetres_with_the_training_loss():
    t = ViaPoint()  # the UR10, 150 knots
    inputs = torch.tensor([[0.775, -0.025, 0.525, 0.725, 0.275, 0.375], [0.72, 0.0, 0.5, 0.7, 0.3, 0.4]],
                          dtype=torch.float64)
    problem = t.instance_problem(inputs)
    names = [r.name for r in problem.residuals]
    assert names == ["torque", "torque_limit", "velocity_limit", "terminal_braking", "via", "goal"]
    assert all(r.gradient for r in problem.residuals[-2:]) and set(problem.weights) == set(names)
    assert problem.q.shape == (2, 150, 6) and set(problem.data) == {"via", "goal", "t_via", "t_goal"}
    sol = problem.solve(max_iterations=80, radius=1.0)
    via, goal = t.errors(sol.q, inputs)
    assert (via < 5).all() and (goal < 5).all(), (via, goal)
    before = t.errors(problem.q, inputs)
    assert (before[0] > 50).all() and (before[1] > 50).all()
    # the solved loss is the training loss: Σ w·(the layer's dynamics and braking terms) + w_p·(via + goal)
    layer = bandprec.DynamicsLayer(t.robot, dt=t.dt, residuals=bandprec.default_residuals() + t.task_residuals()[:1])
    q = torch.tensor(sol.q)
    _, losses = layer(q, torch.tensor(problem.q_start))
    weights = t.schedule().weights(1)
    total = sum(weights[k] * v for k, v in losses.items()) + sum(
        weights[k] * v for k, v in t.loss_terms(inputs, bandprec.Trajectory(q, torch.tensor(problem.q_start)), q).items())
    np.testing.assert_allclose(total.detach().numpy(), sol.loss, rtol=1e-9)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"robot": "kuka"}, r"robot must be one of \['kinova', 'panda', 'ur10'\]"),
        ({"via_time": 1.2}, r"via_time must lie inside the trajectory \(0, 1.2\) s"),
        ({"via_time": -0.1}, r"via_time must be a number > 0"),
        ({"frame": "nose"}, r"frame 'nose' is no frame of the ur10"),
        ({"test_grid": [3, 0]}, r"test_grid\[1\] must be an integer"),
        ({"knots": "8"}, r"knots must be an integer"),
        ({"braking_knots": -1}, r"braking_knots must be an integer"),
        ({"dynamics_weights": {"torque": 1.0}}, r"dynamics_weights"),
        ({"speed": 1.0}, r"unknown options \['speed'\]"),
    ],
)
def test_bad_options_are_refused_by_name(options, message):
    with pytest.raises(bandprec.ConfigError, match=message):
        ViaPoint(**options)

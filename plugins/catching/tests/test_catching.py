"""The catching plugin: ball model and eq. 25, scene, loss terms, networks, schedule, planner, smoke run."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
import torch
from bandprec_catching import BALL_FRAME, START, Catching, SceneConfig, base_time, flight, sample_throws, scene
from bandprec_catching import loss as L
from bandprec_catching.ball import TARGET_POSITION_BOX, TARGET_VELOCITY_BOX
from bandprec_catching.plan.planner import Catcher
from hypothesis import given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.training import train as tr

floats = st.floats(-5, 5, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.tuples(floats, floats, st.floats(0.01, 3.0)), st.tuples(floats, floats, floats))
def test_base_time_is_the_downward_z0_crossing(p, v):
    p0, v0 = torch.tensor([p], dtype=torch.float64), torch.tensor([v], dtype=torch.float64)
    t, ok = base_time(p0, v0)
    assert ok.item() and t.item() > 0  # a ball above z = 0 always comes down
    pz, vz = flight(p0, v0, t)
    assert abs(pz[0, 2].item()) < 1e-9 and vz[0, 2].item() < 0


def test_base_time_flags_balls_that_never_reach_z0():
    p0 = torch.tensor([[1.0, 0.0, -0.5]], dtype=torch.float64)  # below z = 0, thrown down
    v0 = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    t, ok = base_time(p0, v0)
    assert not ok.item() and t.item() == 0.0 and torch.isfinite(t).all()


def test_sampled_throws_trace_back_to_the_target_box():
    throws = sample_throws(256, torch.Generator().manual_seed(0))
    p1, v1 = flight(throws[:, :3], throws[:, 3:], torch.ones(256, dtype=torch.float64))
    for k, (lo, hi) in enumerate(TARGET_POSITION_BOX):
        assert (p1[:, k] >= lo - 1e-12).all() and (p1[:, k] <= hi + 1e-12).all()
    for k, (lo, hi) in enumerate(TARGET_VELOCITY_BOX):
        assert (v1[:, k] >= lo - 1e-12).all() and (v1[:, k] <= hi + 1e-12).all()
    wide = sample_throws(4096, torch.Generator().manual_seed(0), margin=0.1)
    p1, v1 = flight(wide[:, :3], wide[:, 3:], torch.ones(4096, dtype=torch.float64))
    for k, (lo, hi) in enumerate(TARGET_POSITION_BOX + TARGET_VELOCITY_BOX):
        x, pad = torch.cat([p1, v1], 1)[:, k], 0.1 * (hi - lo)
        assert (x >= lo - pad - 1e-12).all() and (x <= hi + pad + 1e-12).all()
        assert (x < lo).any() and (x > hi).any()
    with pytest.raises(ValueError, match="margin"):
        sample_throws(4, torch.Generator(), margin=0.9)


def test_scene_is_a_task_option():
    small = Catching(scene={"r_ball": 0.0375})
    assert small.scene.r_ball == 0.0375 and small.scene.cos_theta_max < SceneConfig().cos_theta_max
    q = torch.tensor([START], dtype=torch.float64)
    lift = small.kinematics.position(q, small.frame) - Catching().kinematics.position(q, Catching().frame)
    axis = Catching().kinematics.z_axis(q, Catching().frame)
    drop = SceneConfig().ball_height - small.scene.ball_height  # the smaller ball sits deeper in the torus
    torch.testing.assert_close(lift, -drop * axis)
    with pytest.raises(ValueError, match="unknown scene option"):
        Catching(scene={"radius": 0.04})


def test_scene_frames_and_eq19():
    cfg = SceneConfig()
    assert math.degrees(math.acos(cfg.cos_theta_max)) == pytest.approx(63.54, abs=0.01)
    model = scene()
    data = model.createData()
    q = np.array(START)
    pin.framesForwardKinematics(model, data, q)
    ball, bat, tool = (data.oMf[model.getFrameId(n)] for n in (BALL_FRAME, "bat", "tool0"))
    np.testing.assert_allclose(ball.rotation, tool.rotation, atol=1e-12)  # z axis = torus axis
    np.testing.assert_allclose(ball.translation - bat.translation, cfg.ball_height * bat.rotation[:, 2], atol=1e-12)
    np.testing.assert_allclose(model.armature, bandprec.model.robots.UR10_ARMATURE)
    np.testing.assert_allclose(ball.translation, [1.0, 0.3, 0.05], atol=2e-3)  # the start faces the box centre
    with pytest.raises(ValueError, match="falls through"):
        SceneConfig(r_ball=0.03)


def _balance(task, q, t_catch):
    start = q[:, 0]
    return L.balance(task.kinematics, task.frame, q, start, t_catch, task.dt, task.scene.cos_theta_max, 0.9)


def test_ball_at_rest_on_a_level_bat_has_no_balance_loss():
    task = Catching(knots=10)
    # find a configuration with a level bat (torus axis straight up) by a few Gauss-Newton steps
    q = torch.tensor(START, dtype=torch.float64)
    for _ in range(50):
        q = q.detach().requires_grad_()
        err = task.kinematics.z_axis(q, task.frame) - torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        (jac,) = torch.autograd.functional.jacobian(lambda x: task.kinematics.z_axis(x, task.frame), (q,))
        q = q - torch.linalg.lstsq(jac, err[:, None]).solution[:, 0]
    assert task.kinematics.z_axis(q, task.frame)[2] > 0.999999
    traj = q.detach().expand(1, 10, 6).clone()
    assert _balance(task, traj, torch.tensor([0.0], dtype=torch.float64)).item() == 0.0


def test_tilted_bat_past_theta_max_is_penalised_with_gradient_through_rz_only():
    task = Catching(knots=10)
    tilted = torch.tensor(START, dtype=torch.float64) + torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    q = tilted.expand(1, 10, 6).clone().requires_grad_()
    z = task.kinematics.z_axis(q[0, 0].detach(), task.frame)
    tilt = math.degrees(math.acos(float(z[2])))
    assert tilt > 63.6  # past θ_max for a ball at rest (gravity only)
    value = _balance(task, q, torch.tensor([0.0], dtype=torch.float64))
    assert value.item() > 0
    value.backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0
    # before ⌈t_catch⌉ nothing counts
    assert _balance(task, q.detach(), torch.tensor([1.0], dtype=torch.float64)).item() == 0.0


def test_balance_force_carries_no_gradient():
    """With R_z held fixed, the penalty is constant in q: the force (eq. 20–21) is stop-gradient."""
    task = Catching(knots=6)
    q = torch.tensor(START, dtype=torch.float64).expand(1, 6, 6).clone()
    q = q + 0.01 * torch.randn(1, 6, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    q.requires_grad_()
    kin = task.kinematics
    original = kin.placement

    def frozen(qq, frame):
        p, r = original(qq, frame)
        return p, r.detach()

    kin.placement = frozen
    try:
        value = _balance(task, q, torch.tensor([0.0], dtype=torch.float64))
        assert not value.requires_grad  # no path from q to the penalty but through R_z
    finally:
        kin.placement = original
    assert _balance(task, q, torch.tensor([0.0], dtype=torch.float64)).requires_grad


def test_at_time_interpolates_eq4_and_eq5():
    q = torch.arange(1.0, 6.0, dtype=torch.float64).view(1, 5, 1).repeat(1, 1, 6)  # q_t = t
    start = torch.zeros(1, 6, dtype=torch.float64)
    t = torch.tensor([2.25 * 0.008], dtype=torch.float64, requires_grad=True)
    qc, qd = L.at_time(q, start, t, 0.008)
    torch.testing.assert_close(qc[0], torch.full((6,), 2.25, dtype=torch.float64))
    torch.testing.assert_close(qd[0], torch.full((6,), 1 / 0.008, dtype=torch.float64))
    qc.sum().backward()
    assert t.grad.item() == pytest.approx(6 / 0.008)  # the catch time receives a gradient
    qc, qd = L.at_time(q, start, torch.tensor([9.0], dtype=torch.float64), 0.008)  # after the end: at rest
    torch.testing.assert_close(qc[0], torch.full((6,), 5.0, dtype=torch.float64))
    assert qd.abs().max() == 0


def test_networks_shapes_and_ablations():
    task = Catching(knots=12)
    throws = sample_throws(3, torch.Generator().manual_seed(1))
    traj = task.build_model()(throws)
    assert traj.q.shape == (3, 12, 6) and traj.q_start.shape == (3, 6)
    t_base = traj.extras["t_base"]
    assert ((traj.extras["t_catch"] - t_base).abs() <= 0.15 + 1e-12).all()
    torch.testing.assert_close(traj.q, torch.tensor(START, dtype=torch.float64).expand(3, 12, 6))
    fixed = Catching(knots=12, fixed_catch_time=True, learn_start=False).build_model()
    traj = fixed(throws)
    torch.testing.assert_close(traj.extras["t_catch"], t_base)
    assert "q0" not in dict(fixed.named_parameters())


def test_blending_schedule_and_catch_time_learning_rate():
    task = Catching(knots=8, learn_start=True)
    model = task.build_model()
    groups = task.param_groups(model)
    assert [g["params"] for g in groups if g["name"] == "start"] == [[model.q0]]
    schedule = task.schedule()
    assert schedule.weights(1)["velocity"] == 0.0 and schedule.lr_factors(1) == {"catch_time": 0.0, "start": 1.0}
    schedule.update(1, {"position": 0.01})  # not yet close enough
    assert schedule.blend == 0.0
    for step in range(3):
        schedule.update(step + 2, {"position": 0.001})
    assert schedule.blend == pytest.approx(0.03)
    assert schedule.weights(5)["velocity"] == schedule.weights(5)["balance"] == pytest.approx(0.03)
    assert schedule.lr_factors(5)["catch_time"] == pytest.approx(0.003)
    schedule.blend = 9.995
    schedule.update(10, {"position": 0.0})
    assert schedule.blend == 10.0  # capped at α_max
    restored = task.schedule()
    restored.load_state_dict(schedule.state_dict())
    assert restored.blend == 10.0 and task.schedule().blend == 0.0  # each run's schedule starts afresh
    assert task.test_weights()["velocity"] == task.test_weights()["balance"] == 10.0
    slow = Catching(knots=8, learn_start=True, start_lr_scale=0.1)
    assert slow.schedule().lr_factors(1)["start"] == 0.1
    fixed = Catching(knots=8)  # the default keeps START: no start group
    assert [g["name"] for g in fixed.param_groups(fixed.build_model())] == ["trajectory", "catch_time"]
    assert set(fixed.schedule().lr_factors(1)) == {"catch_time"}
    with pytest.raises(ValueError, match="start_lr_scale"):
        Catching(knots=8, start_lr_scale=-1)


def test_short_training_run_and_planner(tmp_path):
    options = {"knots": 20, "test_grid": [2, 2, 2, 2, 2, 1], "learn_start": True}
    config = tr.resolve_config({"task": "catching", "steps": 3, "workers": 0, "task_options": options})
    result = tr.train(config, tmp_path / "run", progress=False)
    import csv

    rows = list(csv.DictReader((tmp_path / "run" / "log.csv").read_text().splitlines()))  # the start is logged every step
    assert len(rows) == 3 and float(rows[-1]["x_q0_1"]) == pytest.approx(float(result.model.q0.detach()[1]))
    from bandprec_catching.plan.planner import export

    export(tmp_path / "run", tmp_path / "catcher.pt")
    catcher = Catcher.load(tmp_path / "catcher.pt")
    throws = sample_throws(4, torch.Generator().manual_seed(5)).numpy()
    p0 = np.concatenate([throws[:, :3], [[1.0, 0.0, -0.5], [1e3, 0.0, 5.0]]])
    v0 = np.concatenate([throws[:, 3:], [[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]])
    plan = catcher.plan(p0, v0)
    assert plan.q.shape == (6, 20, 6) and plan.q_start.shape == (6,)
    np.testing.assert_array_equal(plan.p0, p0)
    np.testing.assert_array_equal(plan.v0, v0)
    assert plan.ok.tolist() == [True] * 4 + [False, False]  # never reaches z = 0; far outside the box
    for arr in (plan.q, plan.t_catch, plan.p_catch, plan.v_catch):
        assert np.isfinite(arr).all()
    assert (plan.t_catch[:4] > 0.5).all() and (plan.t_catch[4:] == 0).all()
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        catcher.plan(np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="N ≥ 1"):
        catcher.plan(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="finite"):
        catcher.plan(np.full((1, 3), np.nan), np.zeros((1, 3)))
    metrics = catcher.task.evaluate(catcher.model, catcher.task.test_inputs())
    assert metrics["throws"] == 32 and metrics["catch_error_mean_mm"] > 0 and "collisions" in metrics


def test_shipped_model_and_catch_command(capsys):
    import subprocess
    import sys
    from pathlib import Path

    from bandprec.cli import main

    catcher = Catcher.load()  # the model shipped inside the package
    throws = sample_throws(8, torch.Generator().manual_seed(11)).numpy()
    plan = catcher.plan(throws[:, :3], throws[:, 3:])
    assert plan.ok.all() and plan.q.shape == (8, 225, 6)
    exe = str(Path(sys.executable).with_name("bandprec"))
    p0, v0 = throws[0, :3], throws[0, 3:]
    args = [exe, "catch", "--position", *map(str, p0), "--velocity", *map(str, v0)]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "catch at t = " in proc.stdout and "bat–ball distance at the catch: 0.0 mm" in proc.stdout  # our refinement
    # the others by the command's main() in this process: its exit codes and words, without a process's start each
    with pytest.raises(SystemExit) as usage:  # argparse's usage errors end the process with their code
        main(args[1:] + ["--refine", "newton"])
    err = capsys.readouterr().err
    assert usage.value.code == 2 and "kinematic" in err and "Traceback" not in err
    assert main(["catch", "--position", "1", "0", "-0.5", "--velocity", "0", "0", "-1"]) == 1
    assert "cannot be served" in capsys.readouterr().out
    with pytest.raises(SystemExit) as usage:
        main(["catch", "--position", "1", "0", "--velocity", "0", "0", "-1"])
    assert usage.value.code == 2 and "Traceback" not in capsys.readouterr().err


def test_collision_checker_finds_self_and_mount_collisions():
    from bandprec_catching.collisions import CollisionChecker

    checker = CollisionChecker()
    names = {n for pair in checker.pairs for n in pair}
    assert "mount" in names and ("base_link_0", "mount") not in checker.pairs
    assert not checker.in_collision(np.array(START))
    assert checker.in_collision(np.array([0.0, -1.57, 3.1, 0.0, 0.0, 0.0]))  # elbow folded onto the upper arm
    assert checker.in_collision(np.array([0.0, 1.4, 0.5, 0.0, 0.0, 0.0]))  # arm swung down into the mount
    q = np.stack([np.tile(START, (4, 1)), np.tile([0.0, 1.4, 0.5, 0.0, 0.0, 0.0], (4, 1))])
    assert checker.check(q, every=2).tolist() == [False, True]


def test_mount_clearance_penalises_frames_near_the_pedestal_only():
    task = Catching(knots=4)
    kin = task.kinematics
    frames = [kin.frame_id("wrist_1_link")]
    base = task.scene.base_position
    low_folded = torch.tensor([0.0, 1.4, 0.5, 0.0, 0.0, 0.0], dtype=torch.float64)  # arm swung down by the pedestal
    far = torch.tensor(START, dtype=torch.float64)
    for q, expect_positive in ((low_folded, True), (far, False)):
        traj = q.expand(1, 4, 6).clone().requires_grad_()
        value = L.mount_clearance(kin, frames, traj, base, 0.3, 0.1)
        p = kin.position(q, frames[0])
        rho = float(torch.hypot(p[0] - base[0], p[1] - base[1]))
        assert (value.item() > 0) == expect_positive == (rho < 0.3 and float(p[2]) < base[2] + 0.1)
        if expect_positive:
            value.backward()
            assert traj.grad.abs().sum() > 0


def test_mount_clearance_sums_over_knots_and_frames():
    """Several frames at once (one placement call) give the sum of the frames one at a time, values and gradients."""
    task = Catching(knots=5)
    kin, base = task.kinematics, task.scene.base_position
    frames = [kin.frame_id(f) for f in ("wrist_1_link", "forearm_link", "wrist_2_link", "wrist_1_link")]
    rng = np.random.default_rng(0)
    q0 = torch.tensor([0.0, 1.4, 0.5, 0.0, 0.0, 0.0], dtype=torch.float64) + torch.from_numpy(rng.normal(0, 0.3, (3, 5, 6)))
    together = q0.clone().requires_grad_()
    value = L.mount_clearance(kin, frames, together, base, 0.6, 0.4)
    value.sum().backward()
    apart = q0.clone().requires_grad_()
    summed = sum(L.mount_clearance(kin, [f], apart, base, 0.6, 0.4) for f in frames)
    summed.sum().backward()
    assert value.shape == (3,) and (value > 0).any()
    torch.testing.assert_close(value, summed, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(together.grad, apart.grad, rtol=1e-12, atol=1e-15)

"""The reaching plugin: inputs, model, loss, evaluation, and a short run whose loss falls."""

from __future__ import annotations

import csv

import pytest
import torch
from bandprec_reaching import BOX, START, Reaching

import bandprec
from bandprec.training import train as tr


def test_registered_through_entry_point():
    assert "reaching" in bandprec.available_tasks()
    assert isinstance(bandprec.load_task("reaching"), Reaching)


def test_samples_are_seeded_and_in_the_box():
    task = Reaching(sample_margin=0.0)
    a = task.sample(64, torch.Generator().manual_seed(3))
    b = task.sample(64, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and a.shape == (64, 3) and a.dtype == torch.float64
    for k, (lo, hi) in enumerate(BOX):
        assert (a[:, k] >= lo).all() and (a[:, k] <= hi).all()
    wide = Reaching(sample_margin=0.1).sample(4096, torch.Generator().manual_seed(3))
    for k, (lo, hi) in enumerate(BOX):
        pad = 0.1 * (hi - lo)
        assert (wide[:, k] >= lo - pad).all() and (wide[:, k] <= hi + pad).all()
        assert (wide[:, k] < lo).any() and (wide[:, k] > hi).any()  # the margin is sampled
    with pytest.raises(ValueError, match="sample_margin"):
        Reaching(sample_margin=-0.1)
    o = Reaching(orientation=True).sample(64, torch.Generator().manual_seed(3))
    assert o.shape == (64, 6)
    torch.testing.assert_close(o[:, 3:].norm(dim=1), torch.ones(64, dtype=torch.float64))
    assert (o[:, 5] <= -torch.cos(torch.deg2rad(torch.tensor(30.0))) + 1e-12).all()  # within 30° of down


def test_untrained_model_rests_at_the_learnable_start():
    task = Reaching(knots=10, reach_time=None)
    model = task.build_model()
    traj = model(task.sample(3, torch.Generator().manual_seed(0)))
    assert traj.q.shape == (3, 10, 6) and traj.q_start.shape == (3, 6)
    start = torch.tensor(START, dtype=torch.float64)
    torch.testing.assert_close(traj.q, start.expand(3, 10, 6))
    traj.q.sum().backward()
    assert model.q0.grad is not None  # the start configuration is a learnable parameter


def test_loss_terms_and_weights():
    task = Reaching(knots=10, reach_time=0.04, orientation=True)
    inputs = task.sample(2, torch.Generator().manual_seed(0))
    traj = task.build_model()(inputs)
    terms = task.loss_terms(inputs, traj, traj.q)
    assert set(terms) == {"position", "orientation"} and terms["position"].shape == (2,)
    pos = task.kinematics.position(traj.q[:, 4:], "tool0")  # knots 5..10
    torch.testing.assert_close(terms["position"], (pos - inputs[:, None, :3]).square().sum(-1).mean(1))
    assert set(task.schedule().weights(1)) == {"torque", "torque_limit", "velocity_limit", "position", "orientation",
                                    "position_curvature"}
    assert task.task_residuals() == []  # the curvature twin stands for the last knot only (reach_time None)
    twin, = Reaching(knots=10, reach_time=None).task_residuals()
    assert twin.name == "position_curvature" and not twin.gradient
    with pytest.raises(ValueError, match="reach_time must lie within"):
        Reaching(knots=10, reach_time=1.0)


def test_test_set_and_metrics():
    task = Reaching(knots=10, reach_time=None, test_grid=3)
    inputs = task.test_inputs()
    assert inputs.shape == (27, 3)
    metrics = task.evaluate(task.build_model(), inputs)
    assert metrics["test_targets"] == 27
    assert metrics["torque_limit_exceeded"] == 0 and metrics["velocity_limit_exceeded"] == 0  # at rest
    assert 0 < metrics["position_error_mean_mm"] <= metrics["position_error_max_mm"]


def test_short_run_reduces_the_loss(tmp_path):
    """60 steps on a small problem bring the tool much closer to the test targets (the default recipe, but for
    a learning rate that suits this network of 32 hidden units: the default's is for 256)."""
    config = tr.resolve_config(
        {"task": "reaching", "steps": 60, "workers": 0, "lr": 0.03, "task_options": {"knots": 20, "hidden": 32}}
    )
    tr.train(config, tmp_path / "run", progress=False)
    _config, task, model = tr.load_run(tmp_path / "run")
    before = task.evaluate(task.build_model(), task.test_inputs())["position_error_mean_mm"]  # resting at q_0
    after = task.evaluate(model, task.test_inputs())["position_error_mean_mm"]
    assert after < 0.75 * before, (before, after)
    with open(tmp_path / "run" / "log.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 60 and all(float(r["total"]) > 0 for r in rows)


def test_panda_reaching_trains_with_the_defaults(tmp_path):
    """A 7-joint robot (the Panda, fingers locked) trains with the layer's defaults: no damping chosen."""
    config = tr.resolve_config(
        {"task": "reaching", "steps": 60, "workers": 0, "lr": 0.03,
         "task_options": {"robot": "panda", "knots": 20, "hidden": 32}}
    )
    assert config.damping == 0.0 and config.trust_radius is not None
    tr.train(config, tmp_path / "run", progress=False)
    _config, task, model = tr.load_run(tmp_path / "run")
    assert task.robot.dof == 7 and task.frame_name == "panda_hand_tcp"
    before = task.evaluate(task.build_model(), task.test_inputs())["position_error_mean_mm"]
    after = task.evaluate(model, task.test_inputs())["position_error_mean_mm"]
    assert after < 0.75 * before, (before, after)


def test_unknown_robot_is_named():
    with pytest.raises(ValueError, match=r"robot must be one of \['panda', 'ur10'\]"):
        Reaching(robot="kuka")

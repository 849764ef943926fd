"""Training with limits as constraints: the layer's bound terms, the shared multipliers' dual-ascent step against an
independent computation, and their checkpoint (a resumed run equals an uninterrupted one bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _strategies import arrays, floats
from _toy import HOME, Toy
from _trajectories import DT, VEL_MAX, D
from hypothesis import given, settings

import bandprec
from bandprec.residuals.constraints import VelocityBound, shift_key
from bandprec.training import train as tr
from bandprec.training.multipliers import SharedMultipliers


@pytest.fixture(autouse=True)
def toy_registered():
    bandprec.register_task("toy", Toy)


def _config(**kw):
    return tr.resolve_config({"task": "toy", "limits": "constraints", **kw})


def test_the_layer_keeps_the_limits_as_constraints():
    layer = tr.build_layer(Toy(), _config(constraint_fraction=0.8))
    assert layer.names == ["torque", "torque_bound", "velocity_bound", "position_bound"]
    assert {t.fraction for t in layer.residuals[1:]} == {0.8}
    assert tr.build_layer(Toy(), _config(limits="penalty")).names == ["torque", "torque_limit", "velocity_limit"]


@settings(max_examples=20, deadline=None)
@given(arrays((3, 4, D), -2.0, 2.0), arrays((5, D), 0.0, 0.5), floats(0.1, 1.0), floats(0.5, 1.0))
def test_the_dual_step_follows_the_batch_worst_velocity(steps, shift, rate, fraction):
    """σ ← max(0, σ + rate·max_b g_b), g = |v|/(f·q̇*) − 1 computed here from the knots."""
    q = HOME.numpy() + np.cumsum(steps * VEL_MAX * DT, axis=1)  # [3, 4, D]: up to twice the limit
    multipliers = SharedMultipliers([VelocityBound(fraction)], penalty=10.0, rate=rate)
    multipliers.shifts = {"velocity_bound": shift.copy()}
    row = multipliers.update(bandprec.model.robots.ur10(), DT, torch.from_numpy(q), HOME.expand(3, D))
    knots = np.concatenate([np.broadcast_to(HOME.numpy(), (3, 1, D)), q, q[:, -1:]], axis=1)  # q_0..q_T, q_{T+1} = q_T
    g = np.abs(np.diff(knots, axis=1) / DT) / (fraction * VEL_MAX) - 1  # [3, T+1, D]
    expected = np.maximum(shift + rate * g.max(axis=0), 0.0)
    np.testing.assert_allclose(multipliers.shifts["velocity_bound"], expected, rtol=1e-12, atol=1e-12)
    assert row["excess_velocity"] == pytest.approx(max(g.max(), 0.0), rel=1e-12, abs=1e-12)
    assert row["lambda_velocity"] == pytest.approx(10.0 * expected.max(), rel=1e-12)
    data = multipliers.data(2, 4, D)[shift_key("velocity_bound")]
    assert data.shape == (2, 5, D) and torch.equal(data[1], torch.from_numpy(multipliers.shifts["velocity_bound"]))


def test_a_resumed_constrained_run_equals_an_uninterrupted_one(tmp_path):
    fast = {"constraint_fraction": 0.2}  # a limit the start pose breaks (gravity): the multipliers move
    full = tr.train(_config(steps=5, checkpoint_every=2, **fast), tmp_path / "full", progress=False)
    tr.train(_config(steps=3, checkpoint_every=2, **fast), tmp_path / "part", progress=False)
    resumed = tr.train(_config(steps=5, checkpoint_every=2, **fast), tmp_path / "part", resume=True, progress=False)
    for k, v in full.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k
    saved = tr.load_checkpoint(tmp_path / "full" / "checkpoint.pt")["constraints"]
    again = tr.load_checkpoint(tmp_path / "part" / "checkpoint.pt")["constraints"]
    assert saved["shifts"].keys() == again["shifts"].keys() == {"torque_bound", "velocity_bound", "position_bound"}
    assert any(s.max() > 0 for s in saved["shifts"].values())
    for k in saved["shifts"]:
        assert torch.equal(saved["shifts"][k], again["shifts"][k]), k


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"limits": "hard"}, "limits must be penalty or constraints"),
        ({"constraint_fraction": 0.0}, r"constraint_fraction must lie in \(0, 1\]"),
        ({"constraint_penalty": -1.0}, "constraint_penalty must be a positive number"),
        ({"dual_rate": 2.0}, r"dual_rate must lie in \(0, 1\]"),
    ],
)
def test_constraint_settings_are_checked(overrides, message):
    with pytest.raises(ValueError, match=message):
        _config(**overrides)

"""The robustness envelope: its cells, that every cell's setting reaches the simulation, the timing error,
the command's worst-cell report, and the post-impact (rebound) terms' gradient."""

from __future__ import annotations

import itertools
import json

import mujoco
import numpy as np
import pytest
import torch
from bandprec_catching import SceneConfig, loss
from bandprec_catching.ball import sample_throws
from bandprec_catching.physics import envelope as env
from bandprec_catching.physics import simulation as sim_
from bandprec_catching.physics.contact import contact_model
from bandprec_catching.plan.planner import Catcher
from hypothesis import given, settings
from hypothesis import strategies as st

import bandprec.cli


def test_the_default_envelope_covers_every_declared_setting():
    cells = env.default_envelope()
    assert len(cells) == len(set(cells)) == 26
    contact = {(c.cone, c.restitution, c.friction) for c in cells if c.r_ball is None and not c.bat_delay}
    assert contact == set(itertools.product(("elliptic", "pyramidal"), env.RESTITUTIONS, env.FRICTIONS))
    for cone in ("elliptic", "pyramidal"):
        assert {c.r_ball for c in cells if c.cone == cone and c.r_ball} == set(env.BALL_RADII)
        assert {c.bat_delay for c in cells if c.cone == cone and c.bat_delay} == set(env.BAT_DELAYS)
    assert {0.0375, 0.0425} == set(env.BALL_RADII) and {-0.005, 0.005} == set(env.BAT_DELAYS)


def test_a_cell_sets_the_contact_model_and_the_ball():
    cell = env.Cell("pyramidal", 0.5, 0.8, r_ball=0.0425, bat_delay=0.005)
    contact = cell.contact()
    model = contact_model(cell.scene(SceneConfig()), contact)
    assert model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert model.geom_friction[model.geom("ball").id][0] == pytest.approx(0.8)
    assert model.geom_size[model.geom("ball").id][0] == pytest.approx(0.0425)
    assert sim_.measure_restitution(contact) == pytest.approx(0.5, abs=0.01)
    assert contact.bat_delay == 0.005 and "ball 42.5 mm" in cell.label and "+5 ms" in cell.label
    with pytest.raises(ValueError, match="cone"):
        sim_.ContactConfig(cone="square")
    with pytest.raises(ValueError, match="bat_delay"):
        sim_.ContactConfig(bat_delay=1.0)


@pytest.fixture(scope="module")
def plan():
    throws = sample_throws(2, torch.Generator().manual_seed(11)).numpy()
    return Catcher.load().plan(throws[:, :3], throws[:, 3:])


def test_the_late_bat_runs_the_same_path_later(plan):
    one = sim_.subset(plan, np.arange(1))
    on_time = sim_.simulate(one, record=True).recordings[0]
    late = sim_.simulate(one, sim_.ContactConfig(bat_delay=0.005), record=True).recordings[0]
    shift = 20  # 5 ms at the 0.25 ms step
    assert late.time[0] == on_time.time[0]
    before = np.nonzero(on_time.contact)[0][0] - 1  # before any contact, both bats follow their plans exactly
    np.testing.assert_allclose(late.bat_position[shift:before], on_time.bat_position[: before - shift], atol=1e-12)
    assert np.abs(late.bat_position[shift] - on_time.bat_position[shift]).max() > 1e-4


def test_the_envelope_simulates_every_cell_of_the_plan(plan):
    cells = env.default_envelope()
    result = env.simulate_envelope(plan, cells, workers=2)
    assert len(result.results) == len(cells) and all(r.served == 2 for r in result.results)
    for cell, r in zip(cells, result.results):  # each cell's own setting, the same as simulating it alone
        if cell in (cells[0], cells[-1]):
            alone = sim_.simulate(plan, cell.contact(), cell.scene(plan.scene))
            np.testing.assert_array_equal(alone.verdict, r.verdict)
            np.testing.assert_array_equal(alone.impact_speed, r.impact_speed)
    worst, rate = result.worst
    assert rate == result.rates.min() and worst in cells
    assert result.table().count("\n") == len(cells) + 1 and "(worst)" in result.table()
    assert result.caught_everywhere().shape == (2,)


def test_simulate_prints_the_worst_cell(tmp_path, capsys):
    assert bandprec.cli.main(["simulate", "--throws", "1", "--workers", "2", "--json", str(tmp_path / "e.json")]) == 0
    captured = capsys.readouterr()
    assert "in the worst cell" in captured.out and "26 cells" in captured.out
    assert "simulated 26/26 throws" in captured.err
    summary = json.loads((tmp_path / "e.json").read_text())
    assert len(summary["cells"]) == 26 and 0 <= summary["worst_success_rate"] <= 1
    assert bandprec.cli.main(["simulate", "--throws", "1", "--cone", "pyramidal", "--ball-radius", "37.5"]) == 0
    assert "pyramidal e 0.3 μ 0.5 ball 37.5 mm" in capsys.readouterr().out
    assert bandprec.cli.main(["simulate", "--throws", "1", "--ball-radius", "-3"]) == 2


def test_rebound_velocity_reverses_the_normal_part():
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    v = loss.rebound_velocity(torch.tensor([[1.0, 0.0, -4.0]]), torch.tensor([[0.0, 0.0, -1.0]]), n.float(), 0.5)
    np.testing.assert_allclose(v.numpy(), [[1.0, 0.0, -1.0 + 1.5]])  # relative −3 → +1.5
    away = loss.rebound_velocity(torch.tensor([[0.0, 0.0, 2.0]]), torch.zeros(1, 3), n.float(), 0.5)
    np.testing.assert_allclose(away.numpy(), [[0.0, 0.0, 2.0]])  # no impact: unchanged


@pytest.fixture(scope="module")
def catching():
    return Catcher.load()


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 10_000), restitution=st.sampled_from([0.2, 0.3, 0.5]))
def test_the_rebound_terms_have_the_gradient_of_finite_differences(catching, seed, restitution):
    """Central differences of both terms along a random knot direction and in the catch time, on the UR10 (float64)."""
    task, model = catching.task, catching.model
    throws = sample_throws(2, torch.Generator().manual_seed(seed))
    with torch.no_grad():
        out = model(throws)
    extras = {k: v.detach() for k, v in out.extras.items()}
    start = out.q_start.detach()
    q = out.q.detach().clone().requires_grad_(True)
    gen = torch.Generator().manual_seed(seed + 1)
    direction = torch.randn(q.shape, generator=gen, dtype=torch.float64)
    for name in ("rebound_position", "rebound_rotation"):
        def f(x, name=name):
            return loss.rebound(task.kinematics, task.frame, x, start, extras, task.dt, restitution)[name].sum()

        (grad,) = torch.autograd.grad(f(q), q)
        h = 1e-7  # the term is piecewise smooth (the landing knot can change): a step well inside one piece
        with torch.no_grad():
            fd = (f(q + h * direction) - f(q - h * direction)) / (2 * h)
        assert float((grad * direction).sum()) == pytest.approx(float(fd), rel=1e-4, abs=1e-9)
    t = extras["t_catch"].clone().requires_grad_(True)
    value = loss.rebound(task.kinematics, task.frame, q.detach(), start, {**extras, "t_catch": t}, task.dt, restitution)
    (gt,) = torch.autograd.grad(value["rebound_position"].sum(), t)
    h = 1e-7
    with torch.no_grad():
        up = loss.rebound(task.kinematics, task.frame, q, start, {**extras, "t_catch": t + h}, task.dt, restitution)
        dn = loss.rebound(task.kinematics, task.frame, q, start, {**extras, "t_catch": t - h}, task.dt, restitution)
    fd = (up["rebound_position"] - dn["rebound_position"]) / (2 * h)
    np.testing.assert_allclose(gt.numpy(), fd.numpy(), rtol=1e-3, atol=1e-7)

"""The MuJoCo contact check: calibrated restitution, the verdicts on simple cases, eq. 19, the kinematic drive."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pinocchio as pin
import pytest
import torch
from bandprec_catching import SceneConfig, sample_throws, scene
from bandprec_catching.cli import add, add_simulate  # noqa: F401  (entry points must import)
from bandprec_catching.physics import simulation as sim_
from bandprec_catching.plan.planner import Catcher
from PIL import Image
from scipy.spatial.transform import Rotation

import bandprec.cli

SCENE = SceneConfig()


def _static_bat(contact: sim_.ContactConfig, duration: float, tilt_deg: float = 0.0, velocity=(0.0, 0.0, 0.0)):
    """Times, poses and resting seat of a bat at (1, 0.3, 0) tilted about x, moving at a constant velocity."""
    times = contact.timestep * np.arange(int(round(duration / contact.timestep)) + 1)
    pos = np.array([1.0, 0.3, 0.0]) + np.outer(times, velocity)
    rot = np.repeat(Rotation.from_rotvec([math.radians(tilt_deg), 0.0, 0.0]).as_matrix()[None], len(times), axis=0)
    seat = pos + rot[:, :, 2] * SCENE.ball_height
    return times, pos, rot, seat


def _drop(contact, height, speed=0.0, tilt_deg=0.0, velocity=(0.0, 0.0, 0.0), t_end=0.3, duration=0.8):
    sim = sim_.Simulator(SCENE, contact)
    times, pos, rot, seat = _static_bat(contact, duration, tilt_deg, velocity)
    start = seat[0] + np.array([0.0, 0.0, height])
    return sim_.drive(sim, times, pos, rot, start, np.array([0.0, 0.0, -speed]), t_end, seat[-1], record=True)


@pytest.mark.parametrize("e", [0.3, 0.7])
def test_restitution_is_calibrated_and_independent_of_the_impact_speed(e):
    contact = sim_.ContactConfig(restitution=e)
    assert sim_.measure_restitution(contact, 2.0) == pytest.approx(e, abs=1e-3)  # the calibration speed
    for speed in (0.5, 1.3, 3.0, 4.5):  # normal impact speeds of planned catches are ≈ 2 m/s
        assert sim_.measure_restitution(contact, speed) == pytest.approx(e, abs=0.02)


def test_restitution_is_monotone_in_the_damping_and_its_floor_is_refused():
    rates = [sim_.measure_restitution(sim_.ContactConfig(restitution=e)) for e in (0.05, 0.1, 0.15, 0.2, 0.25)]
    np.testing.assert_allclose(rates, [0.05, 0.1, 0.15, 0.2, 0.25], atol=2e-3)
    with pytest.raises(ValueError, match="below"):
        _ = sim_.ContactConfig(restitution=0.01).solref


def test_gentle_drop_on_a_level_bat_at_rest_is_caught():
    out = _drop(sim_.ContactConfig(), height=0.005)
    assert out.verdict == sim_.CAUGHT
    assert out.final_offset < 1e-3 and out.contact_offset < 1e-6  # dropped along the axis
    assert 0 < out.impact_speed < 0.5


def test_hard_impact_on_a_static_bat_bounces_out():
    out = _drop(sim_.ContactConfig(restitution=0.7), height=0.01, speed=5.0)
    assert out.verdict == sim_.BOUNCED
    assert out.impact_speed == pytest.approx(5.0, abs=0.05)
    assert out.recording.ball[:, 2].max() > out.recording.ball[0, 2] + 0.1  # it flew up, out of the torus


def test_impact_speed_is_relative_to_a_moving_bat():
    """A ball falling at 2 m/s (gaining g·t) onto a bat rising at 1 m/s meets it at 3 m/s + g·t."""
    out = _drop(sim_.ContactConfig(), height=0.02, speed=2.0, velocity=(0.0, 0.0, 1.0), t_end=0.1, duration=0.2)
    expected = 3.0 + 9.81 * out.first_contact
    assert out.first_contact > 0.005 and out.impact_speed == pytest.approx(expected, abs=0.01)
    # dropped along the axis, it meets the ring all round, along the torus's contact normals (θ_max off the axis)
    assert out.impact_normal_speed == pytest.approx(expected * SCENE.cos_theta_max, abs=0.05)


def test_a_bat_that_moves_away_misses_the_ball():
    out = _drop(sim_.ContactConfig(), height=0.2, velocity=(3.0, 0.0, 0.0))
    assert out.verdict == sim_.MISSED
    assert not out.recording.contact.any() and out.first_contact == 0.0


@pytest.mark.parametrize("tilt, held", [(45.0, True), (58.0, True), (70.0, False), (80.0, False)])
def test_a_seated_ball_stays_below_theta_max_and_rolls_out_beyond_it(tilt, held):
    """Eq. 19: gravity's reaction must stay within θ_max = 63.5° of the torus axis."""
    out = _drop(sim_.ContactConfig(), height=0.0, tilt_deg=tilt, t_end=0.05, duration=0.6)
    assert (out.verdict == sim_.CAUGHT) == held


@pytest.fixture(scope="module")
def shipped_plan():
    throws = sample_throws(3, torch.Generator().manual_seed(4)).numpy()
    return Catcher.load().plan(throws[:, :3], throws[:, 3:])


def test_the_bat_follows_the_plan(shipped_plan):
    """The bat's pose at the knots is Pinocchio's forward kinematics of the planned knots, and each
    step's velocity carries the simulated bat to the next planned pose."""
    plan = shipped_plan
    result = sim_.simulate(plan, record=True)
    model = scene(SCENE)
    data = model.createData()
    frame = model.getFrameId("bat")
    rec = result.recordings[0]
    knots = np.nonzero(np.isclose(np.mod(rec.time + 1e-9, plan.dt), 1e-9, atol=1e-7))[0]
    assert len(knots) > 50
    for k in knots:
        t = int(round(rec.time[k] / plan.dt))
        q = plan.q[0, min(t, plan.q.shape[1]) - 1] if t > 0 else plan.q_start
        pin.framesForwardKinematics(model, data, q)
        np.testing.assert_allclose(rec.bat_position[k], data.oMf[frame].translation, atol=1e-12)
        np.testing.assert_allclose(rec.bat_rotation[k], data.oMf[frame].rotation, atol=1e-12)
    before = rec.time < rec.time[np.argmax(rec.contact)] if rec.contact.any() else slice(None)
    assert rec.bat_drift[before].max() < 1e-9 and rec.bat_rotation_drift[before].max() < 1e-9
    assert rec.bat_drift.max() < 1e-4  # the 10 kg bat yields little to the 57 g ball within one step
    assert rec.bat_rotation_drift.max() < 1e-3


def test_throws_that_cannot_be_served_are_not_simulated(shipped_plan):
    plan = dataclasses.replace(shipped_plan, ok=shipped_plan.ok.copy(), served=shipped_plan.served.copy())
    plan.ok[1] = plan.served[1] = False
    result = sim_.simulate(plan)
    assert result.verdict[1] == sim_.NOT_SERVED
    assert result.served == 2
    assert result.success_rate == pytest.approx(float((result.verdict == sim_.CAUGHT).sum()) / 2)
    assert sum(result.counts().values()) == 3


def test_parallel_simulation_equals_the_serial_one(shipped_plan, monkeypatch):
    monkeypatch.setattr(sim_, "CHUNK", 1)  # three jobs over two processes: two rounds
    reports = []
    serial = sim_.simulate(shipped_plan)
    parallel = sim_.simulate(shipped_plan, workers=2, progress=lambda done, total: reports.append((done, total)))
    assert reports == [(2, 3), (3, 3)]
    for f in ("verdict", "touched", "first_contact", "impact_speed", "impact_normal_speed", "final_offset", "contact_offset"):
        np.testing.assert_array_equal(getattr(serial, f), getattr(parallel, f))


def test_bad_contact_settings_are_refused():
    with pytest.raises(ValueError, match="restitution"):
        sim_.ContactConfig(restitution=1.2)
    with pytest.raises(ValueError, match="physics steps"):
        sim_.ContactConfig(contact_time=0.001, timestep=0.001)


def test_simulate_and_catch_commands(tmp_path, capsys, monkeypatch):
    from bandprec_catching.pictures import figures

    # the GIF of every 10th knot, not every 4th: ≈ 30 frames, not 72 (each a 3-D matplotlib draw, ≈ 0.6 s)
    monkeypatch.setattr(figures, "animate", functools.partial(figures.animate, every=10))
    # one process: the parallel path is test_envelope's and test_parallel_simulation_equals_the_serial_one's
    assert bandprec.cli.main(["simulate", "--throws", "1", "--workers", "1", "--json", str(tmp_path / "s.json")]) == 0
    out = capsys.readouterr().out
    assert "served throws" in out and (tmp_path / "s.json").is_file()
    args = ["catch", "--position", "4.2", "0.3", "-0.855", "--velocity", "-3.2", "0", "5.81", "--plot", str(tmp_path)]
    assert bandprec.cli.main(args) == 0
    assert "simulated:" in capsys.readouterr().out
    for name, frames in (("catch.png", 1), ("joints.png", 1), ("catch.gif", 20)):
        with Image.open(tmp_path / name) as im:
            assert im.width > 300 and im.height > 300
            assert getattr(im, "n_frames", 1) >= frames
            assert len(np.unique(np.asarray(im.convert("L")))) > 10  # not a blank image
    assert bandprec.cli.main(["simulate", "--throws", "0"]) == 2

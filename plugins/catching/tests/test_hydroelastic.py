"""The Drake engine (hydroelastic contact): its calibration, the verdicts on simple cases, planned throws."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch
from bandprec_catching import SceneConfig, sample_throws
from bandprec_catching.physics import simulation as sim_
from bandprec_catching.physics.driver import BatKinematics
from bandprec_catching.plan.planner import Catcher
from scipy.spatial.transform import Rotation

pytest.importorskip("pydrake")  # a fallback only: make install puts Drake in (the drake extra)

from bandprec_catching.physics import hydroelastic as hx  # noqa: E402

SCENE = SceneConfig()


@pytest.fixture(scope="module")
def drake() -> hx.DrakeSimulator:
    return hx.DrakeSimulator(SCENE, sim_.ContactConfig())


def _drop(sim, height, speed=0.0, tilt_deg=0.0, t_end=0.1, duration=0.25):
    """A ball dropped from ``height`` above the seat of a static bat at (1, 0.3, 0) tilted about x."""
    c = sim.contact
    times = c.timestep * np.arange(int(round(duration / c.timestep)) + 1)
    pos = np.repeat(np.array([[1.0, 0.3, 0.0]]), len(times), axis=0)
    rot = np.repeat(Rotation.from_rotvec([math.radians(tilt_deg), 0.0, 0.0]).as_matrix()[None], len(times), axis=0)
    seat = pos[0] + rot[0][:, 2] * SCENE.ball_height
    start = seat + np.array([0.0, 0.0, height])
    return sim.drive(times, pos, rot, start, np.array([0.0, 0.0, -speed]), t_end, seat, record=True)


@pytest.mark.parametrize("e", [0.3, 0.5])
def test_restitution_is_calibrated_and_the_contact_lasts_about_contact_time(e):
    contact = sim_.ContactConfig(restitution=e)
    assert hx.measure_restitution_drake(contact, 2.0) == pytest.approx(e, abs=0.05)  # bisected to ≈ 1e-3
    assert 0.7 * contact.contact_time < hx.contact_duration_drake(contact, 2.0) < 1.5 * contact.contact_time


def test_hunt_crossley_rebounds_less_from_faster_impacts():
    e = [hx.measure_restitution_drake(sim_.ContactConfig(), v) for v in (1.0, 2.0, 4.0)]
    assert e[0] > e[1] > e[2] > 0.1


def test_a_restitution_the_step_cannot_reach_is_refused():
    with pytest.raises(ValueError, match="above"):
        hx.measure_restitution_drake(sim_.ContactConfig(restitution=0.95))
    with pytest.raises(ValueError, match="speed"):
        hx.measure_restitution_drake(sim_.ContactConfig(), 0.0)


def test_the_engine_has_the_simulator_interface(drake):
    assert drake.engine == "drake" and drake.contact == sim_.ContactConfig() and drake.scene_config == SCENE
    assert isinstance(drake.poses, BatKinematics)
    assert isinstance(sim_.make_simulator("drake", SCENE, sim_.ContactConfig()), hx.DrakeSimulator)
    c = drake.contact
    with pytest.raises(ValueError, match="one row per step"):
        drake.drive(np.zeros(3), np.zeros((2, 3)), np.repeat(np.eye(3)[None], 2, axis=0), np.zeros(3), np.zeros(3),
                    c.timestep, np.zeros(3))


def test_gentle_drop_on_a_level_bat_at_rest_is_caught(drake):
    out = _drop(drake, height=0.005)
    assert out.verdict == sim_.CAUGHT
    assert out.final_offset < 2e-3 and out.contact_offset < 1e-6  # dropped along the axis
    assert 0 < out.impact_speed < 0.5
    assert out.recording.bat_drift.max() < 1e-6  # the 10 kg bat barely yields to the resting ball


def test_a_fast_impact_on_a_tilted_bat_bounces_out(drake):
    out = _drop(drake, height=0.01, speed=5.0, tilt_deg=45.0)
    assert out.verdict == sim_.BOUNCED
    assert out.impact_speed == pytest.approx(5.0, abs=0.05)
    assert np.linalg.norm(out.recording.ball[-1] - out.recording.ball[0]) > 0.1  # it left the torus


def test_planned_throws_in_drake_agree_with_mujoco():
    """Two throws of the shipped model through simulate(engine="drake") in two processes, a short hold to keep it
    quick (each still carries the ball in contact for ≈ 0.8 s: 3200 steps)."""
    throws = sample_throws(2, torch.Generator().manual_seed(4)).numpy()
    plan = Catcher.load(None).plan(throws[:, :3], throws[:, 3:])
    contact = sim_.ContactConfig(hold=0.05)
    drake, mujoco = sim_.simulate(plan, contact, engine="drake", workers=2), sim_.simulate(plan, contact)
    np.testing.assert_array_equal(drake.verdict, mujoco.verdict)
    assert drake.success_rate == 1.0
    # the flight and the bat's motion do not depend on the engine: the same first contact
    np.testing.assert_allclose(drake.first_contact, mujoco.first_contact, atol=2 * contact.timestep)
    np.testing.assert_allclose(drake.impact_speed, mujoco.impact_speed, rtol=0.02)
    np.testing.assert_allclose(drake.contact_offset, mujoco.contact_offset, atol=1e-4)


def test_a_missing_drake_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pydrake.multibody.plant", None)
    with pytest.raises(ImportError, match=r"pip install 'bandprec-catching\[drake\]'"):
        hx.require_drake()

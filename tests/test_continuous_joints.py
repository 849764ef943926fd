"""Continuous joints (the Kinova Jaco2's joints 1, 4, 6): angles in bandprec, (cos θ, sin θ) in the URDF's model.

The dynamics on angles must equal Pinocchio's own on the original URDF (``pin.rnea`` and its derivatives at
``robot.configuration(θ)``), on both kernel paths; the viewer's joint map must put the URDF's model where the
robot is; joints of more than one coordinate are refused by name.
"""

from __future__ import annotations

import pickle

import numpy as np
import pinocchio as pin
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import bandprec
from bandprec.model import dynamics, robots
from bandprec.viewer.urdf import joint_map

KINOVA = robots.kinova()
ORIGINAL = pin.buildModelFromUrdf(str(robots.kinova_urdf()))
finite = st.floats(-4.0, 4.0, allow_nan=False, allow_infinity=False)
states = arrays(np.float64, st.tuples(st.integers(1, 5), st.just(3), st.just(6)), elements=finite)


def test_the_kinova_loads_with_its_continuous_joints_as_angles():
    assert (ORIGINAL.nq, ORIGINAL.nv) == (9, 6)
    assert KINOVA.dof == 6 and KINOVA.model.nq == 6
    assert KINOVA.continuous_joints == ("j2s6s200_joint_1", "j2s6s200_joint_4", "j2s6s200_joint_6")
    assert KINOVA.urdf == str(robots.kinova_urdf())
    np.testing.assert_array_equal(KINOVA.max_torque, ORIGINAL.effortLimit)
    low, high = KINOVA.model.lowerPositionLimit, KINOVA.model.upperPositionLimit
    continuous = [KINOVA.model.getJointId(n) - 1 for n in KINOVA.continuous_joints]
    assert np.isinf(low[continuous]).all() and np.isinf(high[continuous]).all()  # no position limit
    assert np.isfinite(np.delete(low, continuous)).all()
    again = pickle.loads(pickle.dumps(KINOVA))
    assert again.continuous_joints == KINOVA.continuous_joints and again.source_model.nq == 9


@settings(max_examples=20, deadline=None)
@given(state=states)
def test_dynamics_equal_pinocchio_on_the_original_urdf(state, kernel_path):
    q, v, a = state[:, 0], state[:, 1], state[:, 2]
    tau = dynamics.torque(KINOVA, q, v, a)
    derivatives = dynamics.torque_derivatives(KINOVA, q, v, a)
    data = ORIGINAL.createData()
    for b in range(len(q)):
        config = KINOVA.configuration(q[b])
        reference = pin.rnea(ORIGINAL, data, config, v[b], a[b]) + KINOVA.armature * a[b]
        assert np.abs(tau[b] - reference).max() <= 1e-12 * max(1.0, float(np.abs(reference).max()))
        pin.computeRNEADerivatives(ORIGINAL, data, config, v[b], a[b])
        dq, dv = np.array(data.dtau_dq), np.array(data.dtau_dv)  # in the tangent space: w.r.t. the angle
        mass = np.triu(pin.crba(ORIGINAL, data, config))
        mass = mass + np.triu(mass, 1).T + np.diag(KINOVA.armature)
        for got, ref in zip(derivatives[b], (dq, dv, mass)):
            assert np.abs(got - ref).max() <= 1e-12 * max(1.0, float(np.abs(ref).max()))


def test_the_layer_runs_on_the_kinova():
    rng = np.random.default_rng(0)
    start = np.array([0.0, 2.9, 1.3, -2.0, 1.4, 0.0])
    q = torch.tensor(start + np.cumsum(rng.normal(0, 0.001, (2, 20, 6)), axis=1), requires_grad=True)
    layer = bandprec.DynamicsLayer(KINOVA, dt=0.008)
    q_out, losses = layer(q, torch.tensor(np.stack([start, start])))
    (sum(losses.values()).sum() + q_out[:, -1].square().sum()).backward()
    assert torch.isfinite(q.grad).all() and all(torch.isfinite(v).all() for v in losses.values())


@settings(max_examples=10, deadline=None)
@given(angles=arrays(np.float64, (6,), elements=st.floats(-7.0, 7.0)))
def test_the_viewer_joint_map_puts_the_urdf_model_where_the_robot_is(angles):
    config = joint_map(KINOVA.model, ORIGINAL)(angles)
    np.testing.assert_array_equal(config, KINOVA.configuration(angles))  # one joint map
    mine, theirs = KINOVA.model.createData(), ORIGINAL.createData()
    pin.framesForwardKinematics(KINOVA.model, mine, angles)
    pin.framesForwardKinematics(ORIGINAL, theirs, config)
    for f in range(KINOVA.model.nframes):
        np.testing.assert_allclose(mine.oMf[f].homogeneous, theirs.oMf[f].homogeneous, rtol=0, atol=1e-12)


def test_a_continuous_joint_can_be_locked_at_an_angle():
    robot = bandprec.Robot.from_urdf(robots.kinova_urdf(), locked_joints={"j2s6s200_joint_6": 0.5})
    assert robot.dof == 5 and robot.continuous_joints == ("j2s6s200_joint_1", "j2s6s200_joint_4")
    full = KINOVA.model.createData()
    q = np.array([0.1, 2.9, 1.3, -2.0, 1.4])
    pin.framesForwardKinematics(KINOVA.model, full, np.append(q, 0.5))
    reduced = robot.model.createData()
    pin.framesForwardKinematics(robot.model, reduced, q)
    tool = "j2s6s200_end_effector"
    np.testing.assert_allclose(reduced.oMf[robot.model.getFrameId(tool)].homogeneous,
                               full.oMf[KINOVA.model.getFrameId(tool)].homogeneous, atol=1e-12)


def test_a_joint_of_several_coordinates_is_refused_by_name():
    model = pin.Model()
    model.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "shoulder_ball")
    model.appendBodyToJoint(1, pin.Inertia.Random(), pin.SE3.Identity())
    with pytest.raises(ValueError, match=r"joint 'shoulder_ball' is a JointModelSpherical \(nq = 4, nv = 3\).*Lock it"):
        bandprec.Robot(model, max_torque=[1, 1, 1], max_velocity=[1, 1, 1])


def test_a_urdf_without_limits_asks_for_them(tmp_path):
    urdf = tmp_path / "bare.urdf"
    urdf.write_text(
        '<robot name="bare"><link name="base"/><link name="arm"><inertial><mass value="1"/>'
        '<inertia ixx="1" iyy="1" izz="1" ixy="0" ixz="0" iyz="0"/></inertial></link>'
        '<joint name="spin" type="continuous"><parent link="base"/><child link="arm"/><axis xyz="0 0 1"/></joint></robot>'
    )
    with pytest.raises(ValueError, match=r"gives no effort limit for the joints \['spin'\]: pass max_torque="):
        bandprec.Robot.from_urdf(urdf)
    robot = bandprec.Robot.from_urdf(urdf, max_torque=[5.0], max_velocity=[2.0])
    assert robot.continuous_joints == ("spin",) and robot.dof == 1

"""Property tests of the torch forward kinematics against Pinocchio (real UR10 and a hand-built model)."""

from __future__ import annotations

import functools
import math
import re

import numpy as np
import pinocchio as pin
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bandprec.model.kinematics import Kinematics
from bandprec.model.robots import ur10

TOL = 1e-10
UR10_FRAMES = ["tool0", "wrist_2_link", "ee_link", "shoulder_link", "base_link"]
SETTINGS = settings(max_examples=30, deadline=None)

angles = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False, allow_infinity=False)
speeds = st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False)


def configs(dof: int, elements: st.SearchStrategy[float] = angles) -> st.SearchStrategy[np.ndarray]:
    return arrays(np.float64, (dof,), elements=elements)


@functools.cache
def ur10_setup() -> tuple[pin.Model, Kinematics]:
    robot = ur10()
    return robot.model, Kinematics(robot)


@functools.cache
def toy_setup() -> tuple[pin.Model, Kinematics]:
    """A tree with every supported joint type, a branch, unit unaligned axes and odd placements."""
    rng = np.random.default_rng(7)

    def placement() -> pin.SE3:
        return pin.SE3(pin.rpy.rpyToMatrix(*rng.uniform(-math.pi, math.pi, 3)), rng.uniform(-0.5, 0.5, 3))

    model = pin.Model()
    model.name = "toy"
    rev_axis = np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)
    pri_axis = np.array([0.0, 1.0, 1.0]) / math.sqrt(2.0)
    spec = [  # (name, parent name, joint model)
        ("rev_unaligned", None, pin.JointModelRevoluteUnaligned(rev_axis)),
        ("pri_unaligned", "rev_unaligned", pin.JointModelPrismaticUnaligned(pri_axis)),
        ("px", "pri_unaligned", pin.JointModelPX()),
        ("rx", "px", pin.JointModelRX()),
        ("py", "rev_unaligned", pin.JointModelPY()),  # a second branch off the first joint
        ("rz", "py", pin.JointModelRZ()),
        ("pz", "rz", pin.JointModelPZ()),
        ("ry", "pz", pin.JointModelRY()),
    ]
    ids: dict[str, int] = {}
    for name, parent, jmodel in spec:
        parent_id = 0 if parent is None else ids[parent]
        ids[name] = model.addJoint(parent_id, jmodel, placement(), name)
        model.appendBodyToJoint(ids[name], pin.Inertia.Random(), pin.SE3.Identity())
        model.addFrame(pin.Frame(f"{name}_frame", ids[name], 0, placement(), pin.FrameType.OP_FRAME))
    model.addFrame(pin.Frame("world_fixed", 0, 0, placement(), pin.FrameType.OP_FRAME))
    return model, Kinematics(model)


def toy_frames() -> list[str]:
    model, _ = toy_setup()
    return [f.name for f in model.frames if f.name != "universe"]


def t(a: np.ndarray) -> torch.Tensor:
    return torch.tensor(a, dtype=torch.float64)


def check_against_pinocchio(model: pin.Model, kin: Kinematics, q: np.ndarray, v: np.ndarray, frames: list[str]) -> None:
    """Placement, Jacobian and velocity of every frame in ``frames`` agree with Pinocchio to TOL."""
    data = model.createData()
    pin.forwardKinematics(model, data, q, v)
    pin.updateFramePlacements(model, data)
    for name in frames:
        fid = model.getFrameId(name)
        pos, rot = kin.placement(t(q), name)
        np.testing.assert_allclose(pos.numpy(), data.oMf[fid].translation, atol=TOL, rtol=0, err_msg=name)
        np.testing.assert_allclose(rot.numpy(), data.oMf[fid].rotation, atol=TOL, rtol=0, err_msg=name)
        np.testing.assert_allclose(kin.position(t(q), name).numpy(), data.oMf[fid].translation, atol=TOL, rtol=0)
        np.testing.assert_allclose(kin.z_axis(t(q), name).numpy(), data.oMf[fid].rotation[:, 2], atol=TOL, rtol=0)
        vel = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        lin, ang = kin.velocity(t(q), t(v), name)
        np.testing.assert_allclose(lin.numpy(), vel.linear, atol=TOL, rtol=0, err_msg=name)
        np.testing.assert_allclose(ang.numpy(), vel.angular, atol=TOL, rtol=0, err_msg=name)
    jdata = model.createData()
    for name in frames:
        fid = model.getFrameId(name)
        expected = pin.computeFrameJacobian(model, jdata, q, fid, pin.LOCAL_WORLD_ALIGNED)
        jac = kin.jacobian(t(q), name)
        assert jac.shape == (6, model.nv)
        np.testing.assert_allclose(jac.numpy(), expected, atol=TOL, rtol=0, err_msg=name)


# ---------------------------------------------------------------- UR10 vs Pinocchio


@SETTINGS
@given(q=configs(6), v=configs(6, speeds))
def test_ur10_matches_pinocchio(q: np.ndarray, v: np.ndarray) -> None:
    model, kin = ur10_setup()
    check_against_pinocchio(model, kin, q, v, UR10_FRAMES)


@SETTINGS
@given(q=configs(6))
def test_ur10_autograd_jacobian_of_position_and_z_axis(q: np.ndarray) -> None:
    _, kin = ur10_setup()
    for name in ("tool0", "wrist_2_link"):
        jac = kin.jacobian(t(q), name)
        auto = torch.autograd.functional.jacobian(lambda x: kin.position(x, name), t(q))
        np.testing.assert_allclose(auto.numpy(), jac[:3].numpy(), atol=1e-9, rtol=0)
        # d z / d q_j = ω_j × z for the angular columns ω_j of a revolute robot
        z = kin.z_axis(t(q), name)
        auto_z = torch.autograd.functional.jacobian(lambda x: kin.z_axis(x, name), t(q))
        expected_z = torch.linalg.cross(jac[3:].T, z.expand(6, 3), dim=-1).T
        np.testing.assert_allclose(auto_z.numpy(), expected_z.numpy(), atol=1e-9, rtol=0)


@SETTINGS
@given(
    data=st.data(),
    shape=st.tuples(st.integers(1, 3), st.integers(1, 4)),
)
def test_ur10_batched_equals_per_configuration(data: st.DataObject, shape: tuple[int, int]) -> None:
    model, kin = ur10_setup()
    q = data.draw(arrays(np.float64, (*shape, 6), elements=angles))
    v = data.draw(arrays(np.float64, (*shape, 6), elements=speeds))
    pos, rot = kin.placement(t(q), "tool0")
    jac = kin.jacobian(t(q), "tool0")
    lin, ang = kin.velocity(t(q), t(v), "tool0")
    z = kin.z_axis(t(q), "tool0")
    assert pos.shape == (*shape, 3) and rot.shape == (*shape, 3, 3) and z.shape == (*shape, 3)
    assert jac.shape == (*shape, 6, 6) and lin.shape == (*shape, 3) and ang.shape == (*shape, 3)
    pdata = model.createData()
    fid = model.getFrameId("tool0")
    for b in range(shape[0]):
        for k in range(shape[1]):
            p1, r1 = kin.placement(t(q[b, k]), "tool0")
            l1, a1 = kin.velocity(t(q[b, k]), t(v[b, k]), "tool0")
            torch.testing.assert_close(pos[b, k], p1, atol=1e-14, rtol=0)
            torch.testing.assert_close(rot[b, k], r1, atol=1e-14, rtol=0)
            torch.testing.assert_close(jac[b, k], kin.jacobian(t(q[b, k]), "tool0"), atol=1e-14, rtol=0)
            torch.testing.assert_close(lin[b, k], l1, atol=1e-14, rtol=0)
            torch.testing.assert_close(ang[b, k], a1, atol=1e-14, rtol=0)
            pin.framesForwardKinematics(model, pdata, q[b, k])
            np.testing.assert_allclose(pos[b, k].numpy(), pdata.oMf[fid].translation, atol=TOL, rtol=0)


def test_batched_autograd_through_sum() -> None:
    """Gradients of a batched loss flow to every configuration (rows 0..2 of J per sample)."""
    _, kin = ur10_setup()
    q = torch.linspace(-2.0, 2.0, 2 * 3 * 6, dtype=torch.float64).reshape(2, 3, 6).requires_grad_(True)
    target = torch.tensor([0.5, -0.2, 0.8], dtype=torch.float64)
    loss = (kin.position(q, "tool0") - target).square().sum()
    (grad,) = torch.autograd.grad(loss, q)
    with torch.no_grad():
        jac = kin.jacobian(q, "tool0")[..., :3, :]
        expected = 2 * torch.einsum("...i,...ij->...j", kin.position(q, "tool0") - target, jac)
    torch.testing.assert_close(grad, expected, atol=1e-12, rtol=0)


def test_frame_by_index_equals_by_name_and_universe_is_identity() -> None:
    model, kin = ur10_setup()
    q = t(np.array([0.3, -1.2, 0.7, 2.0, -0.4, 1.1]))
    fid = model.getFrameId("tool0")
    assert kin.frame_id("tool0") == fid
    torch.testing.assert_close(kin.jacobian(q, fid), kin.jacobian(q, "tool0"), atol=0, rtol=0)
    pos, rot = kin.placement(q, "universe")
    torch.testing.assert_close(pos, torch.zeros(3, dtype=torch.float64), atol=0, rtol=0)
    torch.testing.assert_close(rot, torch.eye(3, dtype=torch.float64), atol=0, rtol=0)
    assert torch.count_nonzero(kin.jacobian(q, "universe")) == 0
    assert kin.frame_names == [f.name for f in model.frames]


def test_float32_dtype() -> None:
    model, _ = ur10_setup()
    kin = Kinematics(model, dtype=torch.float32)
    q = np.array([0.3, -1.2, 0.7, 2.0, -0.4, 1.1])
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    pos = kin.position(torch.tensor(q, dtype=torch.float32), "tool0")
    assert pos.dtype == torch.float32
    np.testing.assert_allclose(pos.numpy(), data.oMf[model.getFrameId("tool0")].translation, atol=1e-5, rtol=0)


# ---------------------------------------------------------------- hand-built model: unaligned, prismatic, tree


@SETTINGS
@given(q=configs(8), v=configs(8, speeds))
def test_toy_model_matches_pinocchio(q: np.ndarray, v: np.ndarray) -> None:
    model, kin = toy_setup()
    assert kin.dof == 8
    check_against_pinocchio(model, kin, q, v, toy_frames())


@SETTINGS
@given(q=configs(8))
def test_toy_model_autograd_and_zero_columns(q: np.ndarray) -> None:
    model, kin = toy_setup()
    for name in ("ry_frame", "rx_frame"):
        jac = kin.jacobian(t(q), name)
        auto = torch.autograd.functional.jacobian(lambda x: kin.position(x, name), t(q))
        np.testing.assert_allclose(auto.numpy(), jac[:3].numpy(), atol=1e-9, rtol=0)
    # rx_frame sits on the first branch: joints py, rz, pz, ry (q indices 4..7) do not move it
    jac = kin.jacobian(t(q), "rx_frame")
    assert torch.count_nonzero(jac[:, 4:]) == 0
    # prismatic joints have zero angular columns and a unit linear column (their world axis)
    for frame, joints in (("rx_frame", ("pri_unaligned", "px")), ("ry_frame", ("py", "pz"))):
        jac = kin.jacobian(t(q), frame)
        for joint in joints:
            iq = model.joints[model.getJointId(joint)].idx_q
            assert torch.count_nonzero(jac[3:, iq]) == 0
            assert abs(float(torch.linalg.vector_norm(jac[:3, iq])) - 1.0) < 1e-12


# ---------------------------------------------------------------- errors


def test_unknown_frame_lists_known_frames() -> None:
    _, kin = ur10_setup()
    q = torch.zeros(6, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"no frame 'gripper'.*known frames:.*tool0"):
        kin.position(q, "gripper")
    with pytest.raises(ValueError, match=r"frame index 99 is out of range"):
        kin.jacobian(q, 99)


@pytest.mark.parametrize("shape", [(5,), (2, 7), ()])
def test_wrong_q_dimension(shape: tuple[int, ...]) -> None:
    _, kin = ur10_setup()
    with pytest.raises(ValueError, match=r"expected last dimension 6.*got shape " + re.escape(repr(shape))):
        kin.placement(torch.zeros(shape, dtype=torch.float64), "tool0")
    with pytest.raises(ValueError, match=r"qdot must have shape \[\.\.\., 6\]"):
        kin.velocity(torch.zeros(6, dtype=torch.float64), torch.zeros((*shape[:-1], 4)), "tool0")


@pytest.mark.parametrize(
    "jmodel, shortname",
    [(pin.JointModelSpherical(), "JointModelSpherical"), (pin.JointModelRUBZ(), "JointModelRUBZ")],
)
def test_unsupported_joint_type(jmodel: object, shortname: str) -> None:
    model = pin.Model()
    first = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "fine")
    model.addJoint(first, jmodel, pin.SE3.Identity(), "ball_joint")
    with pytest.raises(ValueError, match=rf"joint 'ball_joint'.*unsupported type {shortname}"):
        Kinematics(model)


def test_wrong_model_argument() -> None:
    with pytest.raises(ValueError, match=r"Robot or a pinocchio.Model, got str"):
        Kinematics("ur10")  # type: ignore[arg-type]

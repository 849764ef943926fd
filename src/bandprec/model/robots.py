"""Ready-made robots: the UR10 with the limits and motor inertia of the paper (Sec. 5.1), the Panda and the Kinova Jaco2."""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import numpy as np

from bandprec.model.robot import Robot

__all__ = [
    "PANDA_ARMATURE",
    "PANDA_MAX_TORQUE",
    "PANDA_MAX_VELOCITY",
    "UR10_ARMATURE",
    "UR10_MAX_TORQUE",
    "UR10_MAX_VELOCITY",
    "KINOVA_ARMATURE",
    "example_robot_data_dir",
    "kinova",
    "kinova_urdf",
    "panda",
    "panda_urdf",
    "ur10",
    "ur10_urdf",
]

#: τ* in N·m (Sec. 5.1; the URDF's effort limits differ for the wrists).
UR10_MAX_TORQUE = np.array([330.0, 330.0, 150.0, 56.0, 56.0, 56.0])
#: q̇* in rad/s: 120, 120, 180, 180, 180, 180 °/s (Sec. 5.1).
UR10_MAX_VELOCITY = np.deg2rad([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
#: Motor inertia in kg·m², determined experimentally by the paper's authors (Sec. 5.1).
UR10_ARMATURE = np.array([7.0, 7.0, 2.0, 0.62, 0.62, 0.62])

#: Franka Emika Panda: τ* in N·m and q̇* in rad/s of the manufacturer's specification (Franka Control
#: Interface documentation, "Robot and interface specifications"; the URDF's effort and velocity limits agree).
PANDA_MAX_TORQUE = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
PANDA_MAX_VELOCITY = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
#: Franka publishes no motor inertia, and the URDF has none: an assumption of 0.1 kg·m² per joint
#: (docs/robots.md). Pass ``armature=`` to :func:`panda` to use identified values.
PANDA_ARMATURE = np.full(7, 0.1)
#: The Panda's gripper joints, locked (the arm has 7 joints).
PANDA_FINGERS = ("panda_finger_joint1", "panda_finger_joint2")

#: The Kinova Jaco2 (6 joints, three of them continuous) publishes no motor inertia either, nor does its URDF:
#: an assumption of 0.1 kg·m² per joint, as for the Panda. Its τ* and q̇* are the URDF's effort and velocity limits.
KINOVA_ARMATURE = np.full(6, 0.1)

_UR10_RELATIVE = Path("robots", "ur_description", "urdf", "ur10_robot.urdf")
_PANDA_RELATIVE = Path("robots", "panda_description", "urdf", "panda.urdf")
_KINOVA_RELATIVE = Path("robots", "kinova_description", "robots", "kinova.urdf")


def example_robot_data_dir() -> Path:
    """The ``share/`` folder that holds ``example-robot-data/`` (the ``package_dirs`` for meshes)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise ValueError("the package example-robot-data is not installed (pip install example-robot-data)") from None
    suffix = Path("example-robot-data", _UR10_RELATIVE).as_posix()
    for file in dist.files or ():
        if file.as_posix().endswith(suffix):
            return Path(str(dist.locate_file(file))).parents[len(_UR10_RELATIVE.parts)]
    raise ValueError("example-robot-data is installed but holds no ur10_robot.urdf")


def ur10_urdf() -> Path:
    """Path of the UR10 URDF shipped by example-robot-data."""
    return example_robot_data_dir() / "example-robot-data" / _UR10_RELATIVE


def panda_urdf() -> Path:
    """Path of the Franka Emika Panda URDF shipped by example-robot-data."""
    return example_robot_data_dir() / "example-robot-data" / _PANDA_RELATIVE


def kinova_urdf() -> Path:
    """Path of the Kinova Jaco2 (j2s6s200) URDF shipped by example-robot-data."""
    return example_robot_data_dir() / "example-robot-data" / _KINOVA_RELATIVE


def kinova(armature: np.ndarray | None = None) -> Robot:
    """The Kinova Jaco2 arm (6 joints; joints 1, 4 and 6 are continuous: angles without position limits), with
    its URDF's effort and velocity limits as τ* and q̇*. ``armature`` defaults to :data:`KINOVA_ARMATURE`."""
    return Robot.from_urdf(kinova_urdf(), armature=KINOVA_ARMATURE if armature is None else armature, name="kinova")


def panda(armature: np.ndarray | None = None) -> Robot:
    """The Franka Emika Panda arm (7 joints, the fingers locked) with the manufacturer's limits.

    ``armature`` (kg·m² per joint) defaults to :data:`PANDA_ARMATURE`, an assumption.
    """
    return Robot.from_urdf(
        panda_urdf(), max_torque=PANDA_MAX_TORQUE, max_velocity=PANDA_MAX_VELOCITY,
        armature=PANDA_ARMATURE if armature is None else armature, locked_joints=PANDA_FINGERS, name="panda",
    )


def ur10() -> Robot:
    """The UR10 with the paper's torque and velocity limits and motor inertia (Sec. 5.1)."""
    return Robot.from_urdf(
        ur10_urdf(), max_torque=UR10_MAX_TORQUE, max_velocity=UR10_MAX_VELOCITY, armature=UR10_ARMATURE, name="ur10"
    )

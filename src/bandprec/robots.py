"""Ready-made robots. The UR10 carries the limits and motor inertia of the paper (Sec. 5.1)."""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import numpy as np

from .robot import Robot

__all__ = [
    "UR10_ARMATURE",
    "UR10_MAX_TORQUE",
    "UR10_MAX_VELOCITY",
    "example_robot_data_dir",
    "ur10",
    "ur10_urdf",
]

#: τ* in N·m (Sec. 5.1; the URDF's effort limits differ for the wrists).
UR10_MAX_TORQUE = np.array([330.0, 330.0, 150.0, 56.0, 56.0, 56.0])
#: q̇* in rad/s: 120, 120, 180, 180, 180, 180 °/s (Sec. 5.1).
UR10_MAX_VELOCITY = np.deg2rad([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
#: Motor inertia in kg·m², determined experimentally by the paper's authors (Sec. 5.1).
UR10_ARMATURE = np.array([7.0, 7.0, 2.0, 0.62, 0.62, 0.62])

_UR10_RELATIVE = Path("robots", "ur_description", "urdf", "ur10_robot.urdf")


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


def ur10() -> Robot:
    """The UR10 with the paper's torque and velocity limits and motor inertia (Sec. 5.1)."""
    robot = Robot.from_urdf(
        ur10_urdf(), max_torque=UR10_MAX_TORQUE, max_velocity=UR10_MAX_VELOCITY, armature=UR10_ARMATURE
    )
    robot.name = "ur10"
    return robot

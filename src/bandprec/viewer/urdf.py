"""The robot of a replay and the URDF that holds its meshes: which URDF, where its ``package://`` meshes
are, and how a configuration and the base pose of the animated model map onto the URDF's model."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from bandprec.model.robot import Robot, joint_configuration

__all__ = ["base_offset", "frame_id", "joint_map", "load_visuals", "robot_model", "robot_name"]

#: Ready-made robots by name prefix, and the :mod:`bandprec.model.robots` function that gives their URDF.
_KNOWN = (("ur10", "ur10_urdf"), ("panda", "panda_urdf"))


def robot_name(robot: Any, model: pin.Model) -> str:
    """The robot's name, else the model's, else ``"robot"``."""
    return getattr(robot, "name", None) or model.name or "robot"


def robot_model(
    robot: Robot | pin.Model | str | os.PathLike[str], urdf: str | os.PathLike[str] | None
) -> tuple[pin.Model, Path]:
    """The kinematic model to animate and the URDF that holds its meshes."""
    from bandprec.model import robots

    if isinstance(robot, (str, os.PathLike)):
        path = Path(robot)
        if not path.is_file():
            raise ValueError(f"URDF file not found: {path}")
        try:
            return pin.buildModelFromUrdf(str(path)), Path(urdf) if urdf is not None else path
        except (ValueError, RuntimeError) as exc:
            raise ValueError(f"{path} is not a valid URDF file: {str(exc).splitlines()[0]}") from None
    if isinstance(robot, Robot):
        model = robot.model
        if urdf is None and robot.urdf is not None:  # the URDF it was loaded from holds its meshes
            urdf = robot.urdf
    elif isinstance(robot, pin.Model):
        model = robot
    else:
        raise ValueError(f"robot must be a bandprec.Robot, a pinocchio.Model or a URDF path, got {type(robot).__name__}")
    if urdf is not None:
        path = Path(urdf)
        if not path.is_file():
            raise ValueError(f"URDF file not found: {path}")
        return model, path
    name = robot_name(robot, model).lower()
    for prefix, function in _KNOWN:
        if name.startswith(prefix):
            return model, getattr(robots, function)()
    raise ValueError(f"which URDF holds the meshes of robot {name!r}? pass urdf=")


def load_visuals(urdf: Path, package_dirs: Sequence[str | os.PathLike[str]] | None) -> tuple[pin.Model, pin.GeometryModel]:
    """The URDF's model and visual geometry; ``package_dirs`` default to example-robot-data's share folder
    and the URDF's own folders."""
    dirs = [str(d) for d in package_dirs] if package_dirs is not None else _default_package_dirs(urdf)
    try:
        return pin.buildModelsFromUrdf(str(urdf), package_dirs=dirs, geometry_types=pin.GeometryType.VISUAL)
    except (ValueError, RuntimeError) as exc:
        raise ValueError(f"cannot load the meshes of {urdf}: {str(exc).splitlines()[0]}") from None


def _default_package_dirs(urdf: Path) -> list[str]:
    """Where ``package://`` paths are looked up: example-robot-data's share folder (if installed), the URDF's folders."""
    from bandprec.model.robots import example_robot_data_dir

    dirs = []
    with contextlib.suppress(ValueError):  # not installed: the URDF's own folders only
        dirs.append(str(example_robot_data_dir()))
    dirs += [str(p) for p in urdf.resolve().parents[:4]]
    return dirs


def frame_id(model: pin.Model, name: str) -> int:
    """The id of frame ``name``; a ``ValueError`` listing the known frames if there is none."""
    if not model.existFrame(name):
        known = ", ".join(f.name for f in model.frames)
        raise ValueError(f"the robot has no frame {name!r}; known frames: {known}")
    return int(model.getFrameId(name))


def joint_map(model: pin.Model, urdf_model: pin.Model) -> Callable[[np.ndarray], np.ndarray]:
    """q of ``model`` → q of the URDF's model, by joint name (joints it lacks at rest: 0 clipped to their range,
    a continuous joint at angle 0). A joint that is continuous in the URDF and one coordinate in ``model`` (a
    :class:`~bandprec.Robot` holds continuous joints as angles) is mapped as the dynamics map it
    (:func:`bandprec.model.robot.joint_configuration`: (cos θ, sin θ))."""
    index = []
    for j in range(1, model.njoints):
        name = model.names[j]
        if not urdf_model.existJointName(name):
            raise ValueError(f"the URDF has no joint {name!r}: its meshes do not belong to this robot")
        mine, theirs = model.joints[j], urdf_model.joints[urdf_model.getJointId(name)]
        if theirs.nv != mine.nv or (theirs.nq != mine.nq and not (theirs.nq == 2 and mine.nq == 1)):
            raise ValueError(f"joint {name!r} has {mine.nq} coordinates in the robot but {theirs.nq} in the URDF")
        index.append((mine.idx_q, theirs.idx_q, mine.nq, theirs.nq))
    rest = np.zeros(urdf_model.nv)
    base = joint_configuration(urdf_model, rest)  # continuous joints at (1, 0)
    bounded = np.isfinite(urdf_model.lowerPositionLimit) & np.isfinite(urdf_model.upperPositionLimit)
    base = np.where(bounded, np.clip(base, urdf_model.lowerPositionLimit, urdf_model.upperPositionLimit), base)
    for j in range(1, urdf_model.njoints):  # (cos, sin) pairs stay on the circle whatever their "limits" say
        joint = urdf_model.joints[j]
        if joint.nq == 2 and joint.nv == 1:
            base[joint.idx_q : joint.idx_q + 2] = (1.0, 0.0)

    def convert(q: np.ndarray) -> np.ndarray:
        out = base.copy()
        for i_model, i_urdf, n_model, n_urdf in index:
            if n_model == n_urdf:
                out[i_urdf : i_urdf + n_urdf] = q[i_model : i_model + n_model]
            else:  # an angle onto a continuous joint
                out[i_urdf], out[i_urdf + 1] = np.cos(q[i_model]), np.sin(q[i_model])
        return out

    return convert


def base_offset(model: pin.Model, urdf_model: pin.Model) -> pin.SE3:
    """The world pose of the URDF's root in ``model`` (e.g. a mount): from a root joint both models share."""
    for j in range(1, model.njoints):
        if model.parents[j] == 0 and urdf_model.existJointName(model.names[j]):
            u = urdf_model.getJointId(model.names[j])
            if urdf_model.parents[u] == 0:
                return model.jointPlacements[j] * urdf_model.jointPlacements[u].inverse()
    return pin.SE3.Identity()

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

from bandprec.model.robot import Robot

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
    """q of ``model`` → q of the URDF's model, by joint name (joints it lacks at 0 clipped to their range)."""
    names = list(model.names)[1:]
    index = []
    for j, name in enumerate(names):
        if not urdf_model.existJointName(name):
            raise ValueError(f"the URDF has no joint {name!r}: its meshes do not belong to this robot")
        jid = urdf_model.getJointId(name)
        index.append((model.joints[j + 1].idx_q, urdf_model.joints[jid].idx_q, model.joints[j + 1].nq))
    base = np.clip(np.zeros(urdf_model.nq), urdf_model.lowerPositionLimit, urdf_model.upperPositionLimit)
    base = np.where(np.isfinite(base), base, 0.0)

    def convert(q: np.ndarray) -> np.ndarray:
        out = base.copy()
        for i_model, i_urdf, n in index:
            out[i_urdf: i_urdf + n] = q[i_model: i_model + n]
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

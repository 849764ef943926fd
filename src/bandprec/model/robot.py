"""The robot: a Pinocchio model with the limits and motor inertia of the dynamic loss (Sec. 3, 5.1)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
import pinocchio as pin

__all__ = ["JOINT_TYPES", "JointType", "Robot"]


class JointType(NamedTuple):
    """What the kinematics and the compiled kernels need of a Pinocchio joint type."""

    kind: str  #: "revolute" or "prismatic"
    axis: tuple[float, float, float] | None  #: the fixed axis, or None for one read from the joint
    code: int  #: the compiled kernels' code (enum JointType in _native/csrc/common.hpp)


#: The supported Pinocchio joint types (short names), the one table every path reads.
JOINT_TYPES: dict[str, JointType] = {
    "JointModelRX": JointType("revolute", (1.0, 0.0, 0.0), 0),
    "JointModelRY": JointType("revolute", (0.0, 1.0, 0.0), 1),
    "JointModelRZ": JointType("revolute", (0.0, 0.0, 1.0), 2),
    "JointModelRevoluteUnaligned": JointType("revolute", None, 3),
    "JointModelPX": JointType("prismatic", (1.0, 0.0, 0.0), 4),
    "JointModelPY": JointType("prismatic", (0.0, 1.0, 0.0), 5),
    "JointModelPZ": JointType("prismatic", (0.0, 0.0, 1.0), 6),
    "JointModelPrismaticUnaligned": JointType("prismatic", None, 7),
}


def _vector(name: str, value: Sequence[float] | np.ndarray, joints: Sequence[str], *, positive: bool) -> np.ndarray:
    """A float64 copy of ``value`` checked to have one finite (positive or non-negative) entry per joint."""
    size = len(joints)
    try:
        arr = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a sequence of {size} numbers, got {value!r}") from exc
    if arr.shape != (size,):
        raise ValueError(
            f"{name} must have one entry per joint ({size}: {', '.join(joints)}), got {arr.shape[0]}"
        )
    bad = ~np.isfinite(arr) | ((arr <= 0) if positive else (arr < 0))
    if bad.any():
        kind = "positive" if positive else "non-negative"
        listing = ", ".join(f"{joints[i]} = {arr[i]:g}" for i in np.flatnonzero(bad))
        raise ValueError(f"{name} must be finite and {kind} for every joint; got {listing}")
    return arr


class Robot:
    """A Pinocchio model plus the limits τ*, q̇* and the armature of the dynamic loss.

    The model is copied; the armature (the paper's "additional torques proportional to
    the accelerations", Sec. 5.1) is written into the copy's ``model.armature``, so that
    Pinocchio's RNEA returns τ = RNEA(q, q̇, q̈) + armature ⊙ q̈ and its derivatives carry
    M + diag(armature). Only models whose configuration and velocity spaces coincide
    (nq = nv: revolute and prismatic joints) are supported, as the finite differences
    of eqs. 5 and 6 act on q directly.
    """

    def __init__(
        self,
        model: pin.Model,
        *,
        max_torque: Sequence[float] | np.ndarray,
        max_velocity: Sequence[float] | np.ndarray,
        armature: Sequence[float] | np.ndarray | None = None,
        name: str | None = None,
    ) -> None:
        if not isinstance(model, pin.Model):
            raise ValueError(f"model must be a pinocchio.Model, got {type(model).__name__}")
        if model.nq != model.nv:
            raise ValueError(
                f"the model has nq = {model.nq} but nv = {model.nv}; bandprec needs nq = nv "
                "(revolute or prismatic joints only, no continuous, spherical or free-flyer joints)"
            )
        if model.nv == 0:
            raise ValueError("the model has no degrees of freedom")
        self.model: pin.Model = pin.Model(model)
        self.name: str = name or model.name or "robot"
        joints = self.joint_names
        self.max_torque: np.ndarray = _vector("max_torque", max_torque, joints, positive=True)
        self.max_velocity: np.ndarray = _vector("max_velocity", max_velocity, joints, positive=True)
        if armature is not None:
            self.model.armature = _vector("armature", armature, joints, positive=False)
        self.data: pin.Data = self.model.createData()
        self._pool: pin.ModelPool | None = None

    @classmethod
    def from_urdf(
        cls,
        path: str | os.PathLike[str],
        *,
        max_torque: Sequence[float] | np.ndarray,
        max_velocity: Sequence[float] | np.ndarray,
        armature: Sequence[float] | np.ndarray | None = None,
        locked_joints: Sequence[str] | Mapping[str, float] = (),
        name: str | None = None,
    ) -> Robot:
        """Load a fixed-base robot from a URDF file.

        ``locked_joints`` names joints to remove (Pinocchio's ``buildReducedModel``), e.g. a
        gripper's fingers: a sequence locks them at 0 (or their lower limit where 0 lies
        outside the range), a mapping at the given positions. The limits and the armature are
        then given for the remaining joints, in the order of :attr:`joint_names`.
        """
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ValueError(f"URDF file not found: {path}")
        try:
            model = pin.buildModelFromUrdf(path)
        except (ValueError, RuntimeError) as exc:
            raise ValueError(f"{path} is not a valid URDF file: {str(exc).splitlines()[0]}") from None
        if locked_joints:
            model = _reduced(model, locked_joints)
        return cls(model, max_torque=max_torque, max_velocity=max_velocity, armature=armature, name=name)

    @property
    def dof(self) -> int:
        """Number of joints D."""
        return int(self.model.nv)

    @property
    def armature(self) -> np.ndarray:
        """Motor inertia per joint (kg·m², a copy of ``model.armature``)."""
        return np.array(self.model.armature, dtype=np.float64)

    @property
    def joint_names(self) -> list[str]:
        """Names of the D joints in the order of q."""
        return list(self.model.names)[1:]

    def frame_id(self, name: str) -> int:
        """Index of the named frame; a ``ValueError`` lists the known frames otherwise."""
        if not self.model.existFrame(name):
            known = ", ".join(f.name for f in self.model.frames)
            raise ValueError(f"the robot has no frame {name!r}; known frames: {known}")
        return int(self.model.getFrameId(name))

    def model_pool(self, size: int) -> pin.ModelPool:
        """A Pinocchio ``ModelPool`` of at least ``size`` model/data pairs (cached)."""
        if self._pool is None or self._pool.size() < size:
            self._pool = pin.ModelPool(self.model, size)
        return self._pool

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["data"], state["_pool"]  # scratch space, rebuilt on unpickling
        state.pop("_kernel", None)  # the compiled kernel (bandprec._native.kernels), made again on first use
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.data = self.model.createData()
        self._pool = None

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, dof={self.dof})"


def _reduced(model: pin.Model, locked: Sequence[str] | Mapping[str, float]) -> pin.Model:
    """``model`` with the ``locked`` joints fixed (at the given positions, else 0 clipped to their range)."""
    names = list(model.names)[1:]
    positions = dict(locked) if isinstance(locked, Mapping) else {str(j): None for j in locked}
    unknown = [j for j in positions if j not in names]
    if unknown:
        raise ValueError(f"cannot lock {unknown}: the model has no such joint; its joints are {', '.join(names)}")
    q = pin.neutral(model)
    ids = []
    for joint, value in positions.items():
        jid = model.getJointId(joint)
        jmodel = model.joints[jid]
        if jmodel.nq != 1:
            raise ValueError(f"cannot lock joint {joint!r}: only one-degree-of-freedom joints can be locked")
        i = jmodel.idx_q
        low, high = model.lowerPositionLimit[i], model.upperPositionLimit[i]
        q[i] = float(np.clip(0.0, low, high)) if value is None else float(value)
        ids.append(jid)
    if len(ids) == len(names):
        raise ValueError("cannot lock every joint: the robot would have no degree of freedom left")
    return pin.buildReducedModel(model, ids, q)

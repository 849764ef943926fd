"""The robot: a Pinocchio model with the limits and motor inertia of the dynamic loss (Sec. 3, 5.1)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
import pinocchio as pin

__all__ = ["JOINT_TYPES", "JointType", "Robot", "joint_configuration"]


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
    M + diag(armature). The finite differences of eqs. 5 and 6 act on joint angles and positions
    directly, so every joint has one coordinate: revolute and prismatic joints as they are, and
    continuous joints (Pinocchio's unbounded revolute joints, configuration (cos θ, sin θ)) as the
    angle θ, :attr:`model` holding them as revolute joints of the same axis without position limits
    (:meth:`configuration` maps angles back to the given model's configuration; its dynamics are the
    same). Spherical, planar and free-flyer joints are refused, naming the joint.
    """

    def __init__(
        self,
        model: pin.Model,
        *,
        max_torque: Sequence[float] | np.ndarray,
        max_velocity: Sequence[float] | np.ndarray,
        armature: Sequence[float] | np.ndarray | None = None,
        name: str | None = None,
        urdf: str | os.PathLike[str] | None = None,
    ) -> None:
        if not isinstance(model, pin.Model):
            raise ValueError(f"model must be a pinocchio.Model, got {type(model).__name__}")
        if model.nv == 0:
            raise ValueError("the model has no degrees of freedom")
        continuous = _continuous_joints(model)
        #: The model as given (continuous joints in Pinocchio's (cos θ, sin θ) form), for :meth:`configuration`.
        self.source_model: pin.Model = pin.Model(model)
        #: The names of the continuous joints: in :attr:`model` revolute joints of the same axis, without limits.
        self.continuous_joints: tuple[str, ...] = tuple(model.names[i] for i in continuous)
        self.model: pin.Model = _angle_model(model) if continuous else pin.Model(model)
        #: The URDF the robot was loaded from (:meth:`from_urdf`), or None; the viewer finds the meshes there.
        self.urdf: str | None = None if urdf is None else os.fspath(urdf)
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
        max_torque: Sequence[float] | np.ndarray | None = None,
        max_velocity: Sequence[float] | np.ndarray | None = None,
        armature: Sequence[float] | np.ndarray | None = None,
        locked_joints: Sequence[str] | Mapping[str, float] = (),
        name: str | None = None,
    ) -> Robot:
        """Load a fixed-base robot from a URDF file; the robot remembers it (:attr:`urdf`).

        ``max_torque`` and ``max_velocity`` (τ*, q̇*) default to the URDF's effort and velocity limits (an error
        names the joints where the URDF gives none).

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
        if max_torque is None:
            max_torque = _urdf_limit(model, "effortLimit", "effort", "max_torque", path)
        if max_velocity is None:
            max_velocity = _urdf_limit(model, "velocityLimit", "velocity", "max_velocity", path)
        return cls(model, max_torque=max_torque, max_velocity=max_velocity, armature=armature, name=name, urdf=path)

    def configuration(self, q: np.ndarray) -> np.ndarray:
        """Joint coordinates ``[..., D]`` (angles for continuous joints) as configurations of the given model
        (:attr:`source_model`, ``[..., nq]``: (cos θ, sin θ) for a continuous joint)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape[-1:] != (self.dof,):
            raise ValueError(f"q must have {self.dof} joint coordinates in its last axis, got shape {q.shape}")
        return joint_configuration(self.source_model, q)

    @property
    def dof(self) -> int:
        """Number of joints D."""
        return int(self.model.nv)

    @property
    def position_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The joints' ranges (lower, upper) ``[D]`` each, from :attr:`model` (the URDF's by default); ±∞ where a joint
        has none (continuous joints, and Pinocchio's "unlimited" ±1.8e308). Set them through
        ``model.lowerPositionLimit`` and ``model.upperPositionLimit``."""
        lower = np.array(self.model.lowerPositionLimit, dtype=np.float64)
        upper = np.array(self.model.upperPositionLimit, dtype=np.float64)
        huge = np.finfo(np.float64).max / 2
        return np.where(lower <= -huge, -np.inf, lower), np.where(upper >= huge, np.inf, upper)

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
        state.setdefault("source_model", state["model"])  # a robot pickled before continuous joints and URDFs
        state.setdefault("continuous_joints", ())
        state.setdefault("urdf", None)
        self.__dict__.update(state)
        self.data = self.model.createData()
        self._pool = None

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, dof={self.dof})"


def _urdf_limit(model: pin.Model, attr: str, tag: str, argument: str, path: str) -> np.ndarray:
    """The URDF's limits ``attr`` per velocity coordinate, checked to be positive and finite for every joint."""
    limit = np.array(getattr(model, attr), dtype=np.float64)
    bad = [model.names[i] for i in range(1, model.njoints) if not 0 < limit[model.joints[i].idx_v] < np.inf]
    if bad:
        raise ValueError(f"{path} gives no {tag} limit for the joints {bad}: pass {argument}=")
    return limit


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
        i = jmodel.idx_q
        if jid in _continuous_joints(model):  # at an angle: (cos, sin)
            angle = 0.0 if value is None else float(value)
            q[i : i + 2] = np.cos(angle), np.sin(angle)
        elif jmodel.nq != 1:
            raise ValueError(f"cannot lock joint {joint!r}: only one-degree-of-freedom joints can be locked")
        else:
            low, high = model.lowerPositionLimit[i], model.upperPositionLimit[i]
            q[i] = float(np.clip(0.0, low, high)) if value is None else float(value)
        ids.append(jid)
    if len(ids) == len(names):
        raise ValueError("cannot lock every joint: the robot would have no degree of freedom left")
    return pin.buildReducedModel(model, ids, q)


#: Pinocchio's unbounded revolute joints (configuration (cos θ, sin θ)) and the revolute joint each becomes.
_UNBOUNDED = {"JointModelRUBX": pin.JointModelRX, "JointModelRUBY": pin.JointModelRY, "JointModelRUBZ": pin.JointModelRZ}
_UNBOUNDED_UNALIGNED = "JointModelRevoluteUnboundedUnaligned"
#: Per-velocity arrays of a model that the angle model keeps as they are.
_PER_VELOCITY = (
    "effortLimit", "velocityLimit", "armature", "friction", "damping", "rotorInertia", "rotorGearRatio",
    "lowerEffortLimit", "upperEffortLimit", "lowerVelocityLimit", "upperVelocityLimit",
    "lowerDryFrictionLimit", "upperDryFrictionLimit",
)


def _continuous_joints(model: pin.Model) -> list[int]:
    """The ids of ``model``'s continuous joints; a ValueError names any other joint with nq ≠ 1 or nv ≠ 1."""
    out = []
    for i in range(1, model.njoints):
        joint = model.joints[i]
        short = str(joint.shortname())
        if short in _UNBOUNDED or short == _UNBOUNDED_UNALIGNED:
            out.append(i)
        elif joint.nq != 1 or joint.nv != 1:
            raise ValueError(
                f"joint {model.names[i]!r} is a {short} (nq = {joint.nq}, nv = {joint.nv}): bandprec supports joints of "
                "one coordinate (revolute, prismatic, continuous). Lock it (Robot.from_urdf(..., locked_joints=[...])), "
                "or model it as a chain of revolute or prismatic joints"
            )
    return out


def _angle_model(model: pin.Model) -> pin.Model:
    """``model`` with each continuous joint replaced by a revolute joint of the same axis without position limits:
    the same tree, placements, inertias, frames and limits, so the same dynamics at θ as ``model`` at (cos θ, sin θ)."""
    new = pin.Model()
    new.name, new.gravity = model.name, model.gravity
    lower, upper = [], []
    for i in range(1, model.njoints):
        joint, short = model.joints[i], str(model.joints[i].shortname())
        if short in _UNBOUNDED or short == _UNBOUNDED_UNALIGNED:
            joint = _UNBOUNDED[short]() if short in _UNBOUNDED else pin.JointModelRevoluteUnaligned(np.asarray(joint.axis))
            lower.append([-np.inf])
            upper.append([np.inf])
        else:
            lower.append(model.lowerPositionLimit[joint.idx_q : joint.idx_q + joint.nq])
            upper.append(model.upperPositionLimit[joint.idx_q : joint.idx_q + joint.nq])
        jid = new.addJoint(int(model.parents[i]), joint, model.jointPlacements[i], model.names[i])
        new.appendBodyToJoint(jid, model.inertias[i], pin.SE3.Identity())
    for frame in list(model.frames)[1:]:  # the universe frame exists already; inertias are in the bodies already
        new.addFrame(pin.Frame(frame), False)
    for attr in _PER_VELOCITY:
        setattr(new, attr, np.array(getattr(model, attr)))
    new.lowerPositionLimit, new.upperPositionLimit = np.concatenate(lower), np.concatenate(upper)
    return new


def joint_configuration(model: pin.Model, q: np.ndarray) -> np.ndarray:
    """Joint coordinates ``q`` ``[..., nv]`` of ``model``'s joints (angles for continuous ones) as its configuration
    ``[..., nq]``: (cos θ, sin θ) for a continuous joint, the coordinate itself for any other. The one joint map
    of the dynamics' tests and the viewer."""
    q = np.asarray(q, dtype=np.float64)
    out = np.empty((*q.shape[:-1], model.nq))
    for i in range(1, model.njoints):
        joint = model.joints[i]
        iq, iv = joint.idx_q, joint.idx_v
        if joint.nq == 2 and joint.nv == 1:  # continuous
            out[..., iq], out[..., iq + 1] = np.cos(q[..., iv]), np.sin(q[..., iv])
        else:
            out[..., iq : iq + joint.nq] = q[..., iv : iv + joint.nv]
    return out

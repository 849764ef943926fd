"""The robot: a Pinocchio model with the limits and motor inertia of the dynamic loss (Sec. 3, 5.1)."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

__all__ = ["Robot"]


def _vector(name: str, value: Sequence[float] | np.ndarray, size: int, *, positive: bool) -> np.ndarray:
    """A float64 copy of ``value`` checked to have ``size`` finite (positive or non-negative) entries."""
    try:
        arr = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a sequence of {size} numbers, got {value!r}") from exc
    if arr.shape != (size,):
        raise ValueError(f"{name} must have one entry per joint ({size}), got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if positive and not np.all(arr > 0):
        raise ValueError(f"{name} must be positive, got {arr.tolist()}")
    if not positive and not np.all(arr >= 0):
        raise ValueError(f"{name} must be non-negative, got {arr.tolist()}")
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
        dof = model.nv
        self.max_torque: np.ndarray = _vector("max_torque", max_torque, dof, positive=True)
        self.max_velocity: np.ndarray = _vector("max_velocity", max_velocity, dof, positive=True)
        if armature is not None:
            self.model.armature = _vector("armature", armature, dof, positive=False)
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
    ) -> Robot:
        """Load a fixed-base robot from a URDF file."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ValueError(f"URDF file not found: {path}")
        try:
            model = pin.buildModelFromUrdf(path)
        except (ValueError, RuntimeError) as exc:
            raise ValueError(f"{path} is not a valid URDF file: {str(exc).splitlines()[0]}") from None
        return cls(model, max_torque=max_torque, max_velocity=max_velocity, armature=armature)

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
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.data = self.model.createData()
        self._pool = None

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, dof={self.dof})"

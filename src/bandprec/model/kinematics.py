"""Differentiable, batched forward kinematics in PyTorch for the task losses (Sec. 5.1).

The ball-catching task loss of the paper (Sec. 5.1, eqs. 16–18) needs, at the catch time,
the position f(q) of the end-effector frame, the direction R_z(q) of the frame's z axis
and the frame velocity J(q) q̇, J being the Jacobian of f (eq. 17). :class:`Kinematics`
reads a Pinocchio model once and evaluates these quantities with plain torch operations,
so that they are batched over any leading shape and differentiable by autograd. The
results agree with Pinocchio's ``framesForwardKinematics`` (``data.oMf``),
``computeFrameJacobian`` and ``getFrameVelocity`` in the ``LOCAL_WORLD_ALIGNED``
convention.

Two paths compute the same numbers (to 1e-12 relative on the robots tested): the compiled kernels
of :mod:`bandprec._native.kinematics_kernels` (Pinocchio's own algorithms over the batch, on threads, the
GIL released; the default for float64 CPU tensors where the extension is built), and the torch
reference below, which ``BANDPREC_KERNELS=python`` forces. Other dtypes, other devices and
``jacobian`` with a gradient required take the torch path; so does a model the kernels do not
support, silently, unless ``BANDPREC_KERNELS=compiled`` (then a :class:`~bandprec._native.kernels.KernelError`).
The compiled path is differentiable once (a double backward raises); the torch path any number of times.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin
import torch
from torch import Tensor

from bandprec._native import kernels, kinematics_kernels
from bandprec.model.robot import JOINT_TYPES, Robot

__all__ = ["Kinematics"]


@dataclass(frozen=True)
class _Joint:
    """Constants of one joint, read from the model."""

    name: str
    parent: int
    revolute: bool
    q_index: int
    rotation: np.ndarray  # jointPlacements[i].rotation, 3×3
    translation: np.ndarray  # jointPlacements[i].translation, 3
    axis: np.ndarray  # joint axis in the joint frame, 3


@dataclass(frozen=True)
class _Frame:
    """Constants of one frame: its parent joint, the joints supporting it, its placement."""

    name: str
    parent: int
    chain: tuple[int, ...]  # supporting joints (universe excluded), root to leaf
    rotation: np.ndarray
    translation: np.ndarray


def _skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix [v]× of a 3-vector."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class Kinematics:
    """Batched forward kinematics, frame Jacobian and frame velocity of a revolute/prismatic robot.

    ``Kinematics(robot_or_model, dtype=torch.float64)`` reads the joint tree of a
    :class:`~bandprec.model.robot.Robot` (its ``model``) or of a ``pinocchio.Model`` once;
    evaluation uses torch only. Supported joints: revolute about x, y, z or an arbitrary
    axis (``JointModelRX/RY/RZ``, ``JointModelRevoluteUnaligned``) and prismatic
    (``JointModelPX/PY/PZ``, ``JointModelPrismaticUnaligned``); any other joint type raises
    a ``ValueError``. All methods take q of shape ``[..., D]`` and a frame given by name or
    index, and broadcast over the leading dimensions. ``threads``: the compiled kernels' threads
    (default :func:`bandprec.model.dynamics.default_threads`, read at each call).
    """

    def __init__(
        self, robot_or_model: Robot | pin.Model, *, dtype: torch.dtype = torch.float64, threads: int | None = None
    ) -> None:
        if isinstance(robot_or_model, Robot):
            model = robot_or_model.model
        elif isinstance(robot_or_model, pin.Model):
            model = robot_or_model
        else:
            raise ValueError(
                f"Kinematics needs a bandprec Robot or a pinocchio.Model, got {type(robot_or_model).__name__}"
            )
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating-point torch dtype, got {dtype!r}")
        self.dtype: torch.dtype = dtype
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
        self.threads: int | None = threads
        self._model = model
        self._kernel: object | str | None = None  # made on first use: the kernel, or why it cannot be
        self.model_name: str = str(model.name)

        joints: list[_Joint | None] = [None]  # index 0 is the universe
        for index in range(1, model.njoints):
            jmodel = model.joints[index]
            name = str(model.names[index])
            shortname = str(jmodel.shortname())
            if shortname not in JOINT_TYPES:
                supported = ", ".join(JOINT_TYPES)
                raise ValueError(
                    f"joint {name!r} (index {index}) has the unsupported type {shortname}; "
                    f"Kinematics supports {supported}"
                )
            kind, fixed_axis, _ = JOINT_TYPES[shortname]
            if fixed_axis is None:
                axis = np.array(jmodel.extract().axis, dtype=np.float64).reshape(3)
            else:
                axis = np.array(fixed_axis, dtype=np.float64)
            placement = model.jointPlacements[index]
            joints.append(
                _Joint(
                    name=name,
                    parent=int(model.parents[index]),
                    revolute=kind == "revolute",
                    q_index=int(jmodel.idx_q),
                    rotation=np.array(placement.rotation, dtype=np.float64),
                    translation=np.array(placement.translation, dtype=np.float64).reshape(3),
                    axis=axis,
                )
            )
        self._joints: list[_Joint | None] = joints
        #: Number of joints D (the last dimension of q).
        self.dof: int = int(model.nq)

        frames: list[_Frame] = []
        for frame in model.frames:
            parent = int(frame.parentJoint)
            chain = tuple(int(j) for j in model.supports[parent] if int(j) != 0)
            frames.append(
                _Frame(
                    name=str(frame.name),
                    parent=parent,
                    chain=chain,
                    rotation=np.array(frame.placement.rotation, dtype=np.float64),
                    translation=np.array(frame.placement.translation, dtype=np.float64).reshape(3),
                )
            )
        self._frames: list[_Frame] = frames
        self._frame_ids: dict[str, int] = {}
        for index, frame in enumerate(frames):
            self._frame_ids.setdefault(frame.name, index)  # first match, as model.getFrameId

        self._tensors: dict[torch.device, dict[str, Any]] = {}
        self._tensors[torch.device("cpu")] = self._build_tensors(torch.device("cpu"))

    # ------------------------------------------------------------------ constants

    def _build_tensors(self, device: torch.device) -> dict[str, Any]:
        """The model constants as torch tensors on ``device``."""

        def t(a: np.ndarray) -> Tensor:
            return torch.as_tensor(a, dtype=self.dtype, device=device)

        joints: list[dict[str, Tensor] | None] = [None]
        for joint in self._joints[1:]:
            assert joint is not None
            joints.append(
                {
                    "R": t(joint.rotation),
                    "p": t(joint.translation),
                    "axis": t(joint.axis),
                    "K": t(_skew(joint.axis)),
                    "aaT": t(np.outer(joint.axis, joint.axis)),
                }
            )
        frames = [{"R": t(f.rotation), "p": t(f.translation)} for f in self._frames]
        return {"joints": joints, "frames": frames, "eye": t(np.eye(3))}

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without its compiled kernel (a C++ object; made again on first use)."""
        return {**self.__dict__, "_kernel": None}

    def _compiled(self, q: Tensor) -> object | None:
        """The compiled kernel for ``q`` (float64 on the CPU), or None for the torch path (see the module docstring)."""
        wanted = kernels.mode()
        if wanted == "python" or self.dtype != torch.float64 or q.device.type != "cpu":
            return None
        if self._kernel is None:
            frames = [(f.parent, f.rotation, f.translation) for f in self._frames]
            self._kernel = kinematics_kernels.make_kernel(self._model, frames)
        if isinstance(self._kernel, str):
            if wanted == "compiled":
                raise kernels.KernelError(f"BANDPREC_KERNELS=compiled, but {self._kernel}")
            return None
        return self._kernel

    def _threads(self) -> int:
        return self.threads if self.threads is not None else kernels.default_threads()

    def _constants(self, device: torch.device) -> dict[str, Any]:
        if device not in self._tensors:
            self._tensors[device] = self._build_tensors(device)
        return self._tensors[device]

    # ------------------------------------------------------------------ arguments

    @property
    def frame_names(self) -> list[str]:
        """Names of the model's frames, in index order."""
        return [f.name for f in self._frames]

    def frame_id(self, frame: str | int) -> int:
        """Index of a frame given by name or index; a ``ValueError`` lists the known frames otherwise."""
        if isinstance(frame, str):
            if frame not in self._frame_ids:
                known = ", ".join(self.frame_names)
                raise ValueError(f"the model has no frame {frame!r}; known frames: {known}")
            return self._frame_ids[frame]
        if isinstance(frame, (int, np.integer)) and not isinstance(frame, bool):
            if not 0 <= int(frame) < len(self._frames):
                raise ValueError(
                    f"frame index {int(frame)} is out of range: the model has {len(self._frames)} frames "
                    f"(0..{len(self._frames) - 1})"
                )
            return int(frame)
        raise ValueError(f"a frame is given by name (str) or index (int), got {type(frame).__name__}")

    def _as_q(self, q: Tensor | np.ndarray, name: str = "q") -> Tensor:
        """``q`` as a tensor of ``self.dtype`` with last dimension D (differentiable conversion)."""
        if not isinstance(q, Tensor):
            q = torch.as_tensor(np.asarray(q, dtype=np.float64))
        if q.ndim == 0 or q.shape[-1] != self.dof:
            raise ValueError(
                f"{name} must have shape [..., {self.dof}] (expected last dimension {self.dof}), "
                f"got shape {tuple(q.shape)}"
            )
        if not q.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got dtype {q.dtype}")
        return q.to(self.dtype)

    # ------------------------------------------------------------------ kinematics

    def _joint_placements(self, q: Tensor, chain: tuple[int, ...]) -> dict[int, tuple[Tensor, Tensor, Tensor]]:
        """World rotation ``[..., 3, 3]``, origin ``[..., 3]`` and axis ``[..., 3]`` of the joints in ``chain``.

        oMi = oMparent · jointPlacement · M_joint(q_i), with M_joint a Rodrigues rotation
        R = cos θ I + sin θ [a]× + (1 − cos θ) a aᵀ (revolute) or a translation a q_i (prismatic).
        """
        consts = self._constants(q.device)
        batch = q.shape[:-1]
        out: dict[int, tuple[Tensor, Tensor, Tensor]] = {}
        for index in chain:
            joint = self._joints[index]
            assert joint is not None
            c = consts["joints"][index]
            if joint.parent == 0:
                R0, p0 = c["R"], c["p"]
            else:
                Rp, pp, _ = out[joint.parent]
                R0 = Rp @ c["R"]
                p0 = (Rp @ c["p"].unsqueeze(-1)).squeeze(-1) + pp
            qi = q[..., joint.q_index]
            # the joint's own motion leaves its axis fixed: world axis = oR_parent · R_placement · a
            world_axis = (R0 @ c["axis"].unsqueeze(-1)).squeeze(-1).expand(*batch, 3)
            if joint.revolute:
                cos = torch.cos(qi)[..., None, None]
                sin = torch.sin(qi)[..., None, None]
                motion = cos * consts["eye"] + sin * c["K"] + (1.0 - cos) * c["aaT"]
                R = R0 @ motion
                p = p0.expand(*batch, 3)
            else:
                R = R0.expand(*batch, 3, 3)
                p = p0 + world_axis * qi.unsqueeze(-1)
            out[index] = (R, p, world_axis)
        return out

    def _frame_placement(
        self, q: Tensor, fid: int, joints: dict[int, tuple[Tensor, Tensor, Tensor]]
    ) -> tuple[Tensor, Tensor]:
        frame = self._frames[fid]
        c = self._constants(q.device)["frames"][fid]
        batch = q.shape[:-1]
        if frame.parent == 0:
            return c["p"].expand(*batch, 3), c["R"].expand(*batch, 3, 3)
        Rj, pj, _ = joints[frame.parent]
        R = Rj @ c["R"]
        p = (Rj @ c["p"].unsqueeze(-1)).squeeze(-1) + pj
        return p, R

    def placement(self, q: Tensor | np.ndarray, frame: str | int) -> tuple[Tensor, Tensor]:
        """World position ``[..., 3]`` and rotation ``[..., 3, 3]`` of ``frame`` (Pinocchio's ``data.oMf``).

        The position is the f(q) of the task loss and the rotation's third column its
        R_z(q) (eqs. 16 and 18).
        """
        p, R = self.placements(q, [frame])
        return p[..., 0, :], R[..., 0, :, :]

    def placements(self, q: Tensor | np.ndarray, frames: Sequence[str | int]) -> tuple[Tensor, Tensor]:
        """World positions ``[..., F, 3]`` and rotations ``[..., F, 3, 3]`` of several frames at once (one
        forward kinematics per configuration for all of them; :meth:`placement` for one frame)."""
        fids = [self.frame_id(f) for f in frames]
        q = self._as_q(q)
        kernel = self._compiled(q)
        if kernel is not None:
            return kinematics_kernels.placement(kernel, q, fids, self._threads())
        chain = tuple(sorted({j for fid in fids for j in self._frames[fid].chain}))  # parents before children
        joints = self._joint_placements(q, chain)
        placed = [self._frame_placement(q, fid, joints) for fid in fids]
        batch = q.shape[:-1]
        if not placed:
            return q.new_zeros(*batch, 0, 3), q.new_zeros(*batch, 0, 3, 3)
        return torch.stack([p for p, _ in placed], dim=-2), torch.stack([R for _, R in placed], dim=-3)

    def position(self, q: Tensor | np.ndarray, frame: str | int) -> Tensor:
        """World position f(q) ``[..., 3]`` of ``frame`` (eq. 16)."""
        return self.placement(q, frame)[0]

    def z_axis(self, q: Tensor | np.ndarray, frame: str | int) -> Tensor:
        """The frame's z axis R_z(q) ``[..., 3]`` in world coordinates (eq. 18)."""
        return self.placement(q, frame)[1][..., :, 2]

    def jacobian(self, q: Tensor | np.ndarray, frame: str | int) -> Tensor:
        """Frame Jacobian ``[..., 6, D]`` in the ``LOCAL_WORLD_ALIGNED`` convention (J(q) of eq. 17).

        Rows 0..2 map q̇ to the linear velocity of the frame origin, rows 3..5 to the angular
        velocity, both in world axes. A revolute joint with world axis ω through p_joint
        contributes (ω × (p_frame − p_joint), ω), a prismatic one (ω, 0); joints that do not
        support the frame contribute zero columns. Rows 0..2 equal ∂f/∂q.
        """
        fid = self.frame_id(frame)
        q = self._as_q(q)
        kernel = self._compiled(q)
        if kernel is not None and not (torch.is_grad_enabled() and q.requires_grad):
            return kinematics_kernels.jacobian(kernel, q, fid, self._threads())
        return self._torch_jacobian(q, fid)

    def _torch_jacobian(self, q: Tensor, fid: int) -> Tensor:
        chain = self._frames[fid].chain
        joints = self._joint_placements(q, chain)
        p_frame, _ = self._frame_placement(q, fid, joints)
        batch = q.shape[:-1]
        if self.dof == 0:
            return q.new_zeros(*batch, 6, 0)
        zero = q.new_zeros(*batch, 6)
        columns: list[Tensor] = [zero] * self.dof
        for index in chain:
            joint = self._joints[index]
            assert joint is not None
            _, p, world_axis = joints[index]
            if joint.revolute:
                linear = torch.linalg.cross(world_axis, p_frame - p, dim=-1)
                angular = world_axis
            else:
                linear = world_axis
                angular = torch.zeros_like(world_axis)
            columns[joint.q_index] = torch.cat([linear, angular], dim=-1)
        return torch.stack(columns, dim=-1)

    def velocity(
        self, q: Tensor | np.ndarray, qdot: Tensor | np.ndarray, frame: str | int
    ) -> tuple[Tensor, Tensor]:
        """Linear and angular velocity ``[..., 3]`` of ``frame`` in world axes, J(q) q̇ (eq. 17).

        Equals Pinocchio's ``getFrameVelocity(..., LOCAL_WORLD_ALIGNED)``; the leading
        dimensions of q and q̇ broadcast.
        """
        fid = self.frame_id(frame)
        q, qdot = self._as_q(q), self._as_q(qdot, "qdot")
        kernel = self._compiled(q)
        if kernel is not None and qdot.device == q.device:
            return kinematics_kernels.velocity(kernel, q, qdot, fid, self._threads())
        J = self._torch_jacobian(q, fid)
        twist = (J @ qdot.unsqueeze(-1)).squeeze(-1)
        return twist[..., :3], twist[..., 3:]

    def __repr__(self) -> str:
        return f"Kinematics({self.model_name!r}, dof={self.dof}, frames={len(self._frames)}, dtype={self.dtype})"

"""A-posteriori refinement of planned catches (Sec. 5.5), the paper's and a kinematic one.

* ``"network"`` (the paper's): ask the trajectory network again, for the catch position
  p_catch + (p_catch − f(q(t_catch))); iterated, each pass adds the remaining error again.
* ``"kinematic"`` (ours): move the catch configuration by the smallest joint step Δ that
  puts f exactly on p_catch and keeps the bat axis R_z where the network put it (Gauss–Newton
  on the 5 constraints, minimum-norm steps). Δ enters the trajectory through a quintic ramp that is 0 at
  the start and 1 from the knot before the catch on, so the start stays at rest, the
  catch velocity q̇(t_catch) is unchanged and the balancing tail is shifted rigidly.
* ``"both"``: one network pass, then the kinematic correction.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Literal

import numpy as np
import pinocchio as pin
import torch
from torch import nn

from bandprec import Trajectory
from bandprec.linalg.band import one_torch_thread
from bandprec_catching.geometry import CatchGeometry, HasGeometry, geometry_of
from bandprec_catching.interpolation import at_time, joint_path

__all__ = [
    "METHODS", "Method", "catch_distance", "catch_distances", "correct_catches", "kinematic_correction", "network_passes",
    "network_refinement", "refine",
]

Method = Literal["none", "network", "kinematic", "both"]
METHODS: tuple[str, ...] = ("none", "network", "kinematic", "both")

#: Batches up to this size run on one thread: their ops are too small to split, and idle
#: OpenMP threads competing with other work on the machine cost milliseconds.
SMALL_BATCH = 32


def _threads_for(batch: int) -> contextlib.AbstractContextManager[None]:
    """One torch thread for a small batch (:data:`SMALL_BATCH`)."""
    return one_torch_thread(batch <= SMALL_BATCH)


def network_passes(
    geometry: CatchGeometry | HasGeometry, model: nn.Module, throws: torch.Tensor, iterations: int,
    first: Trajectory | None = None,
) -> Iterator[Trajectory]:
    """The plans after each of ``iterations`` passes of the paper's refinement (Sec. 5.5): the
    network is asked for p_catch + Σ (p_catch − f(q(t_catch))) with the catch timing of its
    unrefined plan ``first`` (computed if not given). ``geometry``: the task's (or the task)."""
    geo = geometry_of(geometry)
    traj = model(throws) if first is None else first
    aim = torch.zeros_like(throws[:, :3])
    for _ in range(iterations):
        qc, _ = at_time(traj.q, traj.q_start, traj.extras["t_catch"], geo.dt)
        aim = aim + traj.extras["p_catch"] - geo.kinematics.position(qc, geo.frame)
        traj = model(throws, aim=aim, timing=traj.extras)
        yield traj


def network_refinement(
    geometry: CatchGeometry | HasGeometry, model: nn.Module, throws: torch.Tensor, iterations: int = 1,
    timing: dict[str, torch.Tensor] | None = None,
) -> Trajectory:
    """The paper's refinement (Sec. 5.5), ``iterations`` passes (:func:`network_passes`); ``timing``:
    the model's :meth:`~bandprec_catching.plan.networks.CatchingModel.timing` of ``throws``, if computed already."""
    traj = model(throws, timing=timing)
    for refined in network_passes(geometry, model, throws, iterations, traj):
        traj = refined
    return traj


def _ramp(u: np.ndarray) -> np.ndarray:
    """The quintic smoothstep 10u³ − 15u⁴ + 6u⁵ on [0, 1] (zero velocity and acceleration at both ends)."""
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10.0 + u * (-15.0 + 6.0 * u))


#: The largest change of one joint in one Gauss–Newton step (rad): a trust region for catch points
#: near the edge of the workspace, where the minimum-norm step grows without bound.
MAX_STEP = 0.2


def _catch_steps(
    model: pin.Model, data: pin.Data, frame: int, qc: np.ndarray, target: np.ndarray, iterations: int,
    tolerance: float, damping: float,
) -> tuple[np.ndarray, np.ndarray]:
    """``[B, D]`` steps Δ with f(qc + Δ) = target and R_z(qc + Δ) = R_z(qc): Gauss–Newton with
    damped minimum-norm steps on 5 constraints, the position and x·R_z = y·R_z = 0 for the bat's
    x and y axes at qc (their linearisation: rotations about y and −x), until every residual is
    below ``tolerance`` (m, rad) or after ``iterations`` steps. No step moves a joint by more than
    :data:`MAX_STEP`. Returns Δ, whether each throw converged, and the position residuals ‖f − target‖
    at qc and at qc + Δ (m)."""
    batch, dof = qc.shape
    if batch == 0:
        return np.zeros_like(qc), np.ones(0, dtype=bool), np.zeros(0), np.zeros(0)
    jac = np.empty((batch, 6, dof))
    position, rotation = np.empty((batch, 3)), np.empty((batch, 3, 3))
    a, b = np.empty((batch, 5, dof)), np.empty((batch, 5))

    def linearise(q: np.ndarray) -> None:
        for i in range(batch):
            jac[i] = pin.computeFrameJacobian(model, data, q[i], frame, pin.LOCAL_WORLD_ALIGNED)  # updates oMf
            placement = data.oMf[frame]
            position[i], rotation[i] = placement.translation, placement.rotation

    linearise(qc)
    plane = rotation[:, :, :2].transpose(0, 2, 1).copy()  # the bat's x and y axes at qc: R_z stays orthogonal to both
    tilt = np.stack([plane[:, 1], -plane[:, 0]], axis=1)  # d(x·z) = y·ω, d(y·z) = −x·ω
    delta = np.zeros_like(qc)
    regulariser = damping * np.eye(5)
    for k in range(iterations + 1):
        if k:
            linearise(qc + delta)
        b[:, :3] = target - position
        b[:, 3:] = -(plane @ rotation[:, :, 2:])[:, :, 0]
        if not k:
            first = np.linalg.norm(b[:, :3], axis=1)
        if k == iterations or np.abs(b).max() < tolerance:
            break
        a[:, :3] = jac[:, :3]
        a[:, 3:] = tilt @ jac[:, 3:]
        at = a.transpose(0, 2, 1)
        step = (at @ np.linalg.solve(a @ at + regulariser, b[:, :, None]))[:, :, 0]
        delta += step * np.minimum(1.0, MAX_STEP / np.abs(step).max(axis=1, initial=1e-300))[:, None]
    return delta, np.abs(b).max(axis=1) < tolerance, first, np.linalg.norm(b[:, :3], axis=1)


def kinematic_correction(
    geometry: CatchGeometry | HasGeometry, trajectory: Trajectory, *, iterations: int = 10, tolerance: float = 1e-7,
    damping: float = 1e-12,
) -> Trajectory:
    """Our refinement (module docstring): f(q(t_catch)) = p_catch to ``tolerance`` (m, in at most
    ``iterations`` Gauss–Newton steps), with the bat axis at the catch and the start unchanged.
    Returns a new trajectory with the extras, ``extras["refined"]`` ``[B]`` (bool): where the
    solve did not converge (a catch point the arm cannot reach with that bat axis, or a catch
    before the first knot), the plan is the network's, unchanged; and ``extras["catch_error"]``
    ``[B]``: the returned plan's ‖f(q(t_catch)) − p_catch‖ (m), from the solve's own residuals.

    On the UR10 the 5 constraints fix the step of the first five joints; the sixth, which
    spins the bat about its axis, stays put. Joint ranges are not enforced. ``geometry``: the task's (or the task).
    """
    geo = geometry_of(geometry)
    q = trajectory.q.detach().to(torch.float64)
    start = trajectory.q_start.detach().to(torch.float64).numpy()
    t_catch, target = trajectory.extras["t_catch"].detach().numpy(), trajectory.extras["p_catch"].detach().numpy()
    corrected, converged, error = correct_catches(geo, q.numpy(), start, t_catch, target, iterations, tolerance, damping)
    extras = {**trajectory.extras, "refined": torch.from_numpy(converged), "catch_error": torch.from_numpy(error)}
    return Trajectory(torch.from_numpy(corrected), trajectory.q_start, extras)


def correct_catches(
    geo: CatchGeometry, q: np.ndarray, start: np.ndarray, t_catch: np.ndarray, target: np.ndarray,
    iterations: int = 10, tolerance: float = 1e-7, damping: float = 1e-12,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`kinematic_correction` on arrays: the knots ``q`` ``[B, T, D]`` and start ``[B, D]``, the catch
    times ``[B]`` and positions ``[B, 3]`` → the corrected knots, whether each converged, the catch errors (m)."""
    qc, last = _catch_configuration(q, start, t_catch, geo.dt)
    delta, converged, before, after = _catch_steps(
        geo.robot.model, geo.robot.data, geo.frame, qc, target, iterations, tolerance, damping
    )
    converged &= last >= 1  # the ramp cannot move a catch before knot 1 (its other end is the fixed start)
    delta[~converged] = 0.0
    knots = np.arange(1, q.shape[1] + 1, dtype=np.float64)
    ramp = _ramp(knots[None, :] / np.maximum(last, 1)[:, None])[:, :, None]  # [B, T, 1]: 1 from the knot before the catch
    # the ramp is 1 at both knots around t_catch, so q(t_catch) = qc + Δ: the solve's last residual is the plan's error
    return q + ramp * delta[:, None], converged, np.where(converged, after, before)


def _catch_configuration(q: np.ndarray, start: np.ndarray, t: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """q(t) (eq. 4, :func:`~bandprec_catching.interpolation.joint_path`) and the knot k ≤ t/Δt before it,
    in NumPy (``at_time`` is the differentiable version; the tests check that they agree)."""
    k = np.floor(np.clip(t / dt, 0.0, q.shape[1])).astype(np.int64)
    return joint_path(q, start, dt, t[:, None])[:, 0], k


def catch_distance(geometry: CatchGeometry | HasGeometry, trajectory: Trajectory) -> np.ndarray:
    """‖f(q(t_catch)) − p_catch‖ per throw (m) with Pinocchio: the cheap twin of ``evaluation.catch_error``
    (q(t) of eq. 4 by :func:`~bandprec_catching.interpolation.joint_path`, then a few µs per throw)."""
    geo = geometry_of(geometry)
    start = trajectory.q_start.detach().to(torch.float64).numpy()
    return catch_distances(
        geo, trajectory.q.detach().to(torch.float64).numpy(), start if start.ndim == 2 else start[:, 1],
        trajectory.extras["t_catch"].detach().to(torch.float64).numpy(), trajectory.extras["p_catch"].detach().numpy(),
    )


def catch_distances(geo: CatchGeometry, q: np.ndarray, start: np.ndarray, t: np.ndarray, target: np.ndarray) -> np.ndarray:
    """:func:`catch_distance` on arrays (knots ``[B, T, D]``, start ``[B, D]``, times ``[B]``, targets ``[B, 3]``)."""
    model, data = geo.robot.model, geo.robot.data
    out = np.empty(len(q))
    for i, qc in enumerate(joint_path(q, start, geo.dt, t[:, None])[:, 0]):
        pin.forwardKinematics(model, data, qc)
        out[i] = math.dist(pin.updateFramePlacement(model, data, geo.frame).translation, target[i])
    return out


def refine(
    geometry: CatchGeometry | HasGeometry, model: nn.Module, throws: torch.Tensor, method: Method = "kinematic",
    iterations: int = 1, timing: dict[str, torch.Tensor] | None = None,
) -> Trajectory:
    """The planned trajectories for ``throws`` ``[B, 6]``, refined by ``method`` (module docstring);
    ``iterations``: passes of the network refinement (``"network"``, ``"both"``); ``timing``: the
    model's ``timing(throws)``, if computed already. ``extras["catch_error"]`` ``[B]`` holds each
    plan's ‖f(q(t_catch)) − p_catch‖ (m). ``geometry``: the task's (or the task)."""
    if method not in METHODS:
        raise ValueError(f"refinement method must be one of {METHODS}, got {method!r}")
    geo = geometry_of(geometry)
    with _threads_for(len(throws)), torch.no_grad():
        if method in ("network", "both") and iterations > 0:
            traj = network_refinement(geo, model, throws, iterations, timing)
        else:
            traj = model(throws, timing=timing)
        if method in ("kinematic", "both"):
            traj = kinematic_correction(geo, traj)
        else:
            traj.extras["catch_error"] = torch.from_numpy(catch_distance(geo, traj))
    return traj

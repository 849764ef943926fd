"""One planned throw in MuJoCo: the bat driven along the plan, the ball's flight and contact, the verdict.

The ball is a free sphere and the bat a ring of capsules that follows the plan: at every
physics step its pose is the forward kinematics of the planned joint trajectory, interpolated
between the 125 Hz knots as a velocity-commanded controller executes it (piecewise-linear q,
eqs. 4–5), and its velocity over the step is the one that carries it to the next pose, so the
contact sees the plan's bat velocity (a teleported mocap body would meet the ball at rest,
docs/design.md). The bat is heavy (10 kg against 57 g) and gravity compensated, with an
isotropic inertia (no gyroscopic torque within a step), and its state is reset every step,
so the ball cannot push it off the plan.

Only the bat and the ball collide; the arm's links are not in the contact model. The ball
flies drag-free, so its flight is exact until it comes near the bat; the simulation starts
then, from the analytic state (MuJoCo's Euler step would drift by ≈ g·t·h/2, 1.2 mm after
1 s at the default h = 0.25 ms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import pinocchio as pin
import torch
from scipy.spatial.transform import Rotation

from .ball import flight
from .contact import ContactConfig, contact_model, require_mujoco
from .interpolation import joint_path
from .scene import BALL_FRAME, BAT_FRAME, SceneConfig, scene

__all__ = [
    "BOUNCED",
    "CAUGHT",
    "BatKinematics",
    "MISSED",
    "NOT_SERVED",
    "Outcome",
    "Recording",
    "SimulationResult",
    "Simulator",
    "drive",
    "simulate_one",
]

#: The verdicts of a throw.
CAUGHT, BOUNCED, MISSED, NOT_SERVED = "caught", "bounced out", "missed", "not served"


@dataclass
class Recording:
    """One simulated throw, every physics step from ``time[0]`` (world frame)."""

    time: np.ndarray  #: [S] s
    ball: np.ndarray  #: [S, 3] ball centre
    bat_position: np.ndarray  #: [S, 3] torus centre
    bat_rotation: np.ndarray  #: [S, 3, 3]
    contact: np.ndarray  #: [S] bool: ball and bat touch
    bat_drift: np.ndarray  #: [S] m: the simulated bat's distance from its planned position after each step
    bat_rotation_drift: np.ndarray  #: [S] rad: the angle between its simulated and planned orientation then


@dataclass
class SimulationResult:
    """Verdicts for N throws (the Plan's order). Times and speeds are 0 where the ball never touched the bat."""

    verdict: np.ndarray  #: [N] str: caught | bounced out | missed | not served
    touched: np.ndarray  #: [N] bool: the ball touched the bat
    first_contact: np.ndarray  #: [N] s after t = 0
    impact_speed: np.ndarray  #: [N] m/s, ball relative to the bat at the contact point, first contact
    impact_normal_speed: np.ndarray  #: [N] m/s, its component along the contact normal
    final_offset: np.ndarray  #: [N] m, ball centre to f(q_T) at the end of the hold, or when it left the seat
    contact_offset: np.ndarray  #: [N] m, ball centre's distance from the bat axis at first contact
    recordings: list[Recording | None] = field(default_factory=list)  #: with ``record=True`` (None: never near the bat)

    @property
    def served(self) -> int:
        """Throws that were served (simulated)."""
        return int((self.verdict != NOT_SERVED).sum())

    @property
    def success_rate(self) -> float:
        """Caught / served (0 if none was served)."""
        return float((self.verdict == CAUGHT).sum() / self.served) if self.served else 0.0

    def counts(self) -> dict[str, int]:
        """Throws per verdict."""
        return {v: int((self.verdict == v).sum()) for v in (CAUGHT, BOUNCED, MISSED, NOT_SERVED)}


class BatKinematics:
    """The Pinocchio scene's bat and ball-seat placements, shared by every engine."""

    def __init__(self, scene_config: SceneConfig) -> None:
        self.model = scene(scene_config)
        self.data = self.model.createData()
        self.bat_frame = self.model.getFrameId(BAT_FRAME)
        self.ball_frame = self.model.getFrameId(BALL_FRAME)

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bat position, rotation and ball-seat position f(q) for configurations ``[S, D]``."""
        pos, rot, seat = np.empty((len(q), 3)), np.empty((len(q), 3, 3)), np.empty((len(q), 3))
        for s, qs in enumerate(q):
            pin.forwardKinematics(self.model, self.data, qs)
            bat = pin.updateFramePlacement(self.model, self.data, self.bat_frame)
            pos[s], rot[s] = bat.translation, bat.rotation
            seat[s] = pin.updateFramePlacement(self.model, self.data, self.ball_frame).translation
        return pos, rot, seat


class Simulator:
    """The MuJoCo engine: its model and data, and the bat's kinematics (:class:`BatKinematics`).

    An engine has ``contact``, ``scene_config``, ``poses`` (a :class:`BatKinematics`) and
    ``drive`` (the signature of :func:`drive` without ``sim``); :func:`simulate_one` needs no more.
    """

    engine = "mujoco"

    def __init__(self, scene_config: SceneConfig, contact: ContactConfig) -> None:
        self.mj = require_mujoco()
        self.contact = contact
        self.scene_config = scene_config
        self.model = contact_model(scene_config, contact)
        self.data = self.mj.MjData(self.model)
        self.poses = BatKinematics(scene_config)

    def drive(
        self, times: np.ndarray, bat_pos: np.ndarray, bat_rot: np.ndarray,
        ball_position: np.ndarray, ball_velocity: np.ndarray, t_end: float, seat: np.ndarray, record: bool = False,
    ) -> Outcome:
        """:func:`drive` in this engine."""
        return drive(self, times, bat_pos, bat_rot, ball_position, ball_velocity, t_end, seat, record)


class Outcome(NamedTuple):
    """One simulated throw."""

    verdict: str
    first_contact: float  #: s (0 if the ball never touched the bat)
    impact_speed: float  #: m/s, ball relative to the bat's contact point at first contact
    impact_normal_speed: float  #: m/s, its component along the contact normal
    final_offset: float  #: m, ball centre to the resting seat at the end (without a recording: when it left the seat)
    contact_offset: float  #: m, the ball centre's distance from the bat axis at first contact
    recording: Recording | None


def drive(
    sim: Simulator, times: np.ndarray, bat_pos: np.ndarray, bat_rot: np.ndarray,
    ball_position: np.ndarray, ball_velocity: np.ndarray, t_end: float, seat: np.ndarray, record: bool = False,
) -> Outcome:
    """Simulate the ball from its state at ``times[0]`` against a bat that follows the given poses exactly.

    ``times`` ``[S]`` are uniform physics steps; ``bat_pos`` ``[S, 3]``, ``bat_rot`` ``[S, 3, 3]`` the
    torus centre and orientation at each. Caught: from ``t_end`` on the ball's centre stays within
    ``seat_tolerance`` of ``seat`` and it ends slower than ``rest_speed``.
    """
    mj, c = sim.mj, sim.contact
    h, steps = c.timestep, len(times) - 1
    bat_qpos = np.concatenate([bat_pos, Rotation.from_matrix(bat_rot).as_quat(scalar_first=True)], axis=1)
    # the bat's velocity over step k carries it exactly to pose k + 1 (free joint: linear in world axes,
    # angular in the body's axes); at rest after the last step
    bat_qvel = np.zeros((steps + 1, 6))
    bat_qvel[:-1, :3] = np.diff(bat_pos, axis=0) / h
    bat_qvel[:-1, 3:] = (Rotation.from_matrix(bat_rot[:-1]).inv() * Rotation.from_matrix(bat_rot[1:])).as_rotvec() / h

    d, m = sim.data, sim.model
    mj.mj_resetData(m, d)
    d.qpos[7:10], d.qpos[10:14] = ball_position, (1.0, 0.0, 0.0, 0.0)
    d.qvel[6:9] = ball_velocity
    d.time = times[0]
    first, speed, normal_speed, off_axis = None, 0.0, 0.0, 0.0
    rec_ball, rec_contact = np.empty((steps + 1, 3)), np.zeros(steps + 1, dtype=bool)
    rec_drift, rec_turn = np.zeros(steps + 1), np.zeros(steps + 1)
    end_step, last, seated = int(round((t_end - times[0]) / h)), steps, True
    for k in range(steps + 1):
        d.qpos[:7], d.qvel[:6] = bat_qpos[k], bat_qvel[k]
        rec_ball[k] = d.qpos[7:10]
        velocity = d.qvel[6:9].copy()
        mj.mj_step(m, d) if k < steps else mj.mj_forward(m, d)  # contacts of state k, then state k + 1
        if k < steps:  # did the bat reach its next pose?
            rec_drift[k + 1] = np.linalg.norm(d.qpos[:3] - bat_pos[k + 1])
            if record:
                q_sim = d.qpos[3:7]
                turn = Rotation.from_quat(q_sim, scalar_first=True).inv() * Rotation.from_matrix(bat_rot[k + 1])
                rec_turn[k + 1] = turn.magnitude()
        rec_contact[k] = d.ncon > 0
        if rec_contact[k] and first is None:
            con = d.contact[0]
            omega = bat_rot[k] @ bat_qvel[k, 3:]
            rel = velocity - (bat_qvel[k, :3] + np.cross(omega, con.pos - bat_pos[k]))
            first, speed, normal_speed = times[k], float(np.linalg.norm(rel)), float(abs(rel @ con.frame[:3]))
            r, axis = rec_ball[k] - bat_pos[k], bat_rot[k][:, 2]
            off_axis = float(np.linalg.norm(r - (r @ axis) * axis))
        if seated and k >= end_step and np.linalg.norm(rec_ball[k] - seat) > c.seat_tolerance:
            seated = False  # out of the bat after t_end: the verdict is known
            if not record:  # a recording goes on to show where the ball goes
                last = k
                break
    n = last + 1
    rest = float(np.linalg.norm(d.qvel[6:9])) <= c.rest_speed
    verdict = MISSED if first is None else CAUGHT if seated and rest else BOUNCED
    recording = (
        Recording(times[:n], rec_ball[:n], bat_pos[:n], bat_rot[:n], rec_contact[:n], rec_drift[:n], rec_turn[:n])
        if record else None
    )
    offset = float(np.linalg.norm(rec_ball[last] - seat))
    return Outcome(verdict, float(first or 0.0), speed, normal_speed, offset, off_axis, recording)


def simulate_one(
    sim: Simulator, q: np.ndarray, q_start: np.ndarray, dt: float, p0: np.ndarray, v0: np.ndarray, record: bool = False
) -> Outcome:
    """Simulate one planned throw: the bat follows q (knots 1..T after q_start; ``contact.bat_delay`` late), then
    rests for ``hold``."""
    c = sim.contact
    t_end = len(q) * dt
    # start 50 ms before the ball first comes within `approach` of the bat (checked at the knots)
    knot_times = np.arange(len(q) + 1) * dt
    bat_knots, _, _ = sim.poses(joint_path(q, q_start, dt, knot_times))
    ball_knots = flight(torch.from_numpy(p0)[None], torch.from_numpy(v0)[None], torch.from_numpy(knot_times))[0].numpy()
    near = np.nonzero(np.linalg.norm(ball_knots - bat_knots, axis=1) < c.approach)[0]
    seat = sim.poses(q[-1:])[2][0]
    if len(near) == 0:
        return Outcome(MISSED, 0.0, 0.0, 0.0, float(np.linalg.norm(ball_knots[-1] - seat)), 0.0, None)
    t0 = max(0.0, knot_times[near[0]] - 0.05)
    t_end += max(c.bat_delay, 0.0)  # a late bat ends late
    times = t0 + c.timestep * np.arange(int(math.ceil((t_end + c.hold - t0) / c.timestep)) + 1)
    bat_pos, bat_rot, _ = sim.poses(joint_path(q, q_start, dt, times - c.bat_delay))
    pb, vb = flight(torch.from_numpy(p0), torch.from_numpy(v0), torch.tensor(t0, dtype=torch.float64))
    return sim.drive(times, bat_pos, bat_rot, pb.numpy(), vb.numpy(), t_end, seat, record)

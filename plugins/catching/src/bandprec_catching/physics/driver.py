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
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import pinocchio as pin
import torch
from scipy.spatial.transform import Rotation

from bandprec_catching.ball import flight
from bandprec_catching.interpolation import joint_path
from bandprec_catching.physics.contact import ContactConfig, contact_model, require_mujoco
from bandprec_catching.scene import BALL_FRAME, BAT_FRAME, SceneConfig, scene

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
    "StepLog",
    "bat_velocities",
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


def bat_velocities(bat_pos: np.ndarray, bat_rot: np.ndarray, h: float) -> np.ndarray:
    """``[S, 6]``: the bat's velocity over step k that carries it exactly to pose k + 1, linear in world axes,
    angular in the body's axes (MuJoCo's free joint); at rest after the last step."""
    velocity = np.zeros((len(bat_pos), 6))
    velocity[:-1, :3] = np.diff(bat_pos, axis=0) / h
    velocity[:-1, 3:] = (Rotation.from_matrix(bat_rot[:-1]).inv() * Rotation.from_matrix(bat_rot[1:])).as_rotvec() / h
    return velocity


class StepLog:
    """The bookkeeping that every engine's drive shares: the per-step record, the first contact, the seat check
    and the verdict. Per step k an engine calls :meth:`ball` (state k), :meth:`bat_moved` (after stepping),
    :meth:`touch` (the contacts of state k) and :meth:`done`; then :meth:`outcome`."""

    def __init__(
        self, contact: ContactConfig, times: np.ndarray, bat_pos: np.ndarray, bat_rot: np.ndarray,
        bat_vel: np.ndarray, t_end: float, seat: np.ndarray, record: bool,
    ) -> None:
        self.contact, self.times, self.bat_pos, self.bat_rot, self.bat_vel = contact, times, bat_pos, bat_rot, bat_vel
        self.seat, self.record = seat, record
        self.steps = steps = len(times) - 1
        self.first: float | None = None
        self.speed = self.normal_speed = self.off_axis = 0.0
        self.rec_ball, self.rec_contact = np.empty((steps + 1, 3)), np.zeros(steps + 1, dtype=bool)
        self.rec_drift, self.rec_turn = np.zeros(steps + 1), np.zeros(steps + 1)
        self.end_step = int(round((t_end - times[0]) / contact.timestep))
        self.last, self.seated = steps, True
        self.velocity = np.zeros(3)

    def ball(self, k: int, position: np.ndarray, velocity: np.ndarray) -> None:
        """The ball's state k (before the step)."""
        self.rec_ball[k] = position
        self.velocity = velocity.copy()

    def bat_moved(self, k: int, position: np.ndarray, quaternion: np.ndarray) -> None:
        """The simulated bat after step k (quaternion scalar first): how far it is from planned pose k + 1."""
        self.rec_drift[k + 1] = np.linalg.norm(position - self.bat_pos[k + 1])
        if self.record:
            turn = Rotation.from_quat(quaternion, scalar_first=True).inv() * Rotation.from_matrix(self.bat_rot[k + 1])
            self.rec_turn[k + 1] = turn.magnitude()

    def touch(self, k: int, touching: bool, where: Callable[[], tuple[np.ndarray, np.ndarray]]) -> None:
        """The contacts of state k; ``where()`` gives the first contact's point and normal (called once)."""
        self.rec_contact[k] = touching
        if touching and self.first is None:
            point, normal = where()
            bat_pos, bat_vel = self.bat_pos[k], self.bat_vel[k]
            omega = self.bat_rot[k] @ bat_vel[3:]
            rel = self.velocity - (bat_vel[:3] + np.cross(omega, point - bat_pos))
            self.first, self.speed = self.times[k], float(np.linalg.norm(rel))
            self.normal_speed = float(abs(rel @ normal))
            r, axis = self.rec_ball[k] - bat_pos, self.bat_rot[k][:, 2]
            self.off_axis = float(np.linalg.norm(r - (r @ axis) * axis))

    def done(self, k: int) -> bool:
        """Whether the verdict is known after state k: the ball left the seat after t_end (a recording goes on)."""
        c = self.contact
        if self.seated and k >= self.end_step and np.linalg.norm(self.rec_ball[k] - self.seat) > c.seat_tolerance:
            self.seated = False  # out of the bat after t_end: the verdict is known
            if not self.record:  # a recording goes on to show where the ball goes
                self.last = k
                return True
        return False

    def outcome(self, ball_velocity: np.ndarray) -> Outcome:
        """The verdict, given the ball's velocity at the end."""
        n, last = self.last + 1, self.last
        rest = float(np.linalg.norm(ball_velocity)) <= self.contact.rest_speed
        verdict = MISSED if self.first is None else CAUGHT if self.seated and rest else BOUNCED
        recording = (
            Recording(
                self.times[:n], self.rec_ball[:n], self.bat_pos[:n], self.bat_rot[:n], self.rec_contact[:n],
                self.rec_drift[:n], self.rec_turn[:n],
            )
            if self.record else None
        )
        offset = float(np.linalg.norm(self.rec_ball[last] - self.seat))
        return Outcome(
            verdict, float(self.first or 0.0), self.speed, self.normal_speed, offset, self.off_axis, recording
        )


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
    steps = len(times) - 1
    bat_qpos = np.concatenate([bat_pos, Rotation.from_matrix(bat_rot).as_quat(scalar_first=True)], axis=1)
    bat_qvel = bat_velocities(bat_pos, bat_rot, c.timestep)
    log = StepLog(c, times, bat_pos, bat_rot, bat_qvel, t_end, seat, record)
    d, m = sim.data, sim.model
    mj.mj_resetData(m, d)
    d.qpos[7:10], d.qpos[10:14] = ball_position, (1.0, 0.0, 0.0, 0.0)
    d.qvel[6:9] = ball_velocity
    d.time = times[0]
    for k in range(steps + 1):
        d.qpos[:7], d.qvel[:6] = bat_qpos[k], bat_qvel[k]
        log.ball(k, d.qpos[7:10], d.qvel[6:9])
        mj.mj_step(m, d) if k < steps else mj.mj_forward(m, d)  # contacts of state k, then state k + 1
        if k < steps:  # did the bat reach its next pose?
            log.bat_moved(k, d.qpos[:3], d.qpos[3:7])
        log.touch(k, d.ncon > 0, lambda: (d.contact[0].pos, d.contact[0].frame[:3]))
        if log.done(k):
            break
    return log.outcome(d.qvel[6:9])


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

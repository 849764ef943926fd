"""Does the ball stay in the bat? A MuJoCo contact simulation of planned catches.

The paper could only replay plans kinematically (Sec. 5.5). Here the ball is a free
sphere and the bat a ring of capsules that follows the plan: at every physics step its
pose is the forward kinematics of the planned joint trajectory, interpolated between
the 125 Hz knots as a velocity-commanded controller executes it (piecewise-linear q,
eqs. 4–5), and its velocity over the step is the one that carries it to the next
pose, so the contact sees the plan's bat velocity (a teleported mocap body would meet
the ball at rest, docs/design.md). The bat is heavy (10 kg against 57 g) and gravity
compensated, with an isotropic inertia (no gyroscopic torque within a step), and its state
is reset every step, so the ball cannot push it off the plan.

Only the bat and the ball collide; the arm's links are not in the contact model. The
ball flies drag-free, so its flight is exact until it comes near the bat; the
simulation starts then, from the analytic state (MuJoCo's Euler step would drift by
≈ g·t·h/2, 1.2 mm after 1 s at the default h = 0.25 ms).

Contact parameters (:class:`ContactConfig`, docs/simulation.md): restitution 0.3, 4 ms
contact time, sliding friction 0.5, rolling friction 0.5 mm. The paper assumes an
inelastic impact ("some kinetic energy can be absorbed on impact", eq. 17); an 80 mm,
57 g ball is a light foam ball, not a tennis ball. MuJoCo's soft contact is a
mass-normalised spring-damper (``solref`` = time constant, damping ratio ζ); ζ is
calibrated so that a straight drop onto the bat rebounds with the set restitution
(averaged over where within a physics step the contact begins).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import pinocchio as pin
import torch
from scipy.spatial.transform import Rotation

from .ball import flight
from .planner import Plan
from .scene import BALL_FRAME, BAT_FRAME, SceneConfig, scene

__all__ = [
    "CAUGHT",
    "BOUNCED",
    "MISSED",
    "NOT_SERVED",
    "ContactConfig",
    "Outcome",
    "SimulationResult",
    "Recording",
    "Simulator",
    "contact_model",
    "drive",
    "joint_path",
    "measure_restitution",
    "simulate",
    "simulate_one",
    "subset",
]

CAUGHT, BOUNCED, MISSED, NOT_SERVED = "caught", "bounced out", "missed", "not served"


def _mujoco():
    try:
        import mujoco
    except ImportError:  # pragma: no cover - the [sim] extra is part of the dev set-up
        raise ImportError(
            "the contact simulation needs MuJoCo: pip install 'bandprec-catching[sim]'"
        ) from None
    return mujoco


@dataclass(frozen=True)
class ContactConfig:
    """Ball–bat contact and simulation settings (SI units)."""

    restitution: float = 0.3  #: normal coefficient of restitution of a ball–bat impact
    contact_time: float = 0.004  #: duration of an impact (half a period of the contact spring)
    friction: float = 0.5  #: sliding friction coefficient
    torsional_friction: float = 0.005  #: m
    rolling_friction: float = 0.0005  #: m (rolling-resistance coefficient ≈ 0.012 × r_ball)
    ball_inertia: float = 0.4  #: moment of inertia / (m r²): 2/5 for a solid (foam) ball, 2/3 for a thin shell
    segments: int = 32  #: capsules in the ring
    timestep: float = 0.00025  #: physics step (16 steps per impact)
    hold: float = 0.5  #: s the arm rests at q_T after the trajectory, the ball must stay
    seat_tolerance: float = 0.01  #: m, the ball's centre within this of f(q): seated in the torus
    rest_speed: float = 0.1  #: m/s, the ball's speed relative to the bat at the end of the hold
    approach: float = 0.3  #: m; the simulation starts 50 ms before the ball comes this close to the bat

    def __post_init__(self) -> None:
        if not 0.0 < self.restitution < 1.0:
            raise ValueError(f"restitution must lie in (0, 1), got {self.restitution!r}")
        if not self.contact_time >= 8 * self.timestep:
            raise ValueError(
                f"contact_time {self.contact_time} s needs at least 8 physics steps: timestep ≤ {self.contact_time / 8} s"
            )
        if min(self.friction, self.torsional_friction, self.rolling_friction) < 0 or self.ball_inertia <= 0:
            raise ValueError("friction coefficients must be ≥ 0 and ball_inertia > 0")
        if self.segments < 8 or self.hold < 0 or self.seat_tolerance <= 0:
            raise ValueError("segments must be ≥ 8, hold ≥ 0 and seat_tolerance > 0")
        if min(self.timestep, self.rest_speed, self.approach) <= 0:
            raise ValueError("timestep, rest_speed and approach must be positive")

    @property
    def solref(self) -> tuple[float, float]:
        """MuJoCo's (time constant, damping ratio ζ), ζ calibrated so that :func:`measure_restitution` gives ``restitution``."""
        zeta = _calibrated_damping_ratio(self.restitution, self.contact_time, self.timestep, self.segments)
        return _time_constant(zeta, self.contact_time), zeta


#: Phases of the first contact within a physics step that the calibration averages over.
_PHASES = (0.0, 0.25, 0.5, 0.75)


def _time_constant(zeta: float, contact_time: float) -> float:
    """MuJoCo's contact spring has natural frequency ω = 1/(time constant · ζ); ω = π/contact_time is held fixed,
    so the stiffness does not change with ζ and the rebound falls monotonically as ζ grows."""
    return contact_time / (math.pi * zeta)


@functools.lru_cache(maxsize=64)
def _calibrated_damping_ratio(restitution: float, contact_time: float, timestep: float, segments: int) -> float:
    """Bisect ζ for the measured restitution (a unilateral spring-damper lets go before it is unloaded,
    so the textbook ζ = −ln e / √(π² + ln² e) rebounds harder than e: 0.24 for e = 0.05).

    ζ stays below contact_time/(2π·timestep), where the time constant reaches MuJoCo's floor of two
    steps; a restitution below what that ζ gives is refused.
    """
    lo, hi = 0.0, contact_time / (2 * math.pi * timestep)
    lowest = _rebound(_time_constant(hi, contact_time), hi, contact_time, timestep, segments)
    if restitution < lowest:
        raise ValueError(
            f"restitution {restitution} is below the {lowest:.3f} that contact_time {contact_time} s reaches with "
            f"timestep {timestep} s: lengthen contact_time or shorten timestep"
        )
    for _ in range(30):
        zeta = (lo + hi) / 2
        e = _rebound(_time_constant(zeta, contact_time), zeta, contact_time, timestep, segments)
        lo, hi = (zeta, hi) if e > restitution else (lo, zeta)
    return (lo + hi) / 2


def contact_model(scene_config: SceneConfig = SceneConfig(), contact: ContactConfig = ContactConfig()):
    """The MuJoCo model: body ``bat`` (a ring of capsules about its z axis, the torus of Sec. 5.1) and ``ball``.

    Both are free bodies; the bat's origin is the torus centre (the Pinocchio frame ``bat``).
    The capsules' chords touch the torus's centre circle at their midpoints, so a seated ball
    rests exactly at f(q) without penetration; their ends lie R(1/cos(π/n) − 1) outside it
    (0.23 mm for n = 32).
    """
    return _model_xml(scene_config, contact, *contact.solref)


def _model_xml(scene_config: SceneConfig, contact: ContactConfig, tc: float, zeta: float):
    mujoco = _mujoco()
    n = contact.segments
    r = scene_config.r_major / math.cos(math.pi / n)
    capsules = []
    for i in range(n):
        a, b = 2 * math.pi * i / n, 2 * math.pi * (i + 1) / n
        ends = f"{r * math.cos(a):.9f} {r * math.sin(a):.9f} 0 {r * math.cos(b):.9f} {r * math.sin(b):.9f} 0"
        capsules.append(f'<geom name="bat{i}" type="capsule" fromto="{ends}" size="{scene_config.r_minor}"/>')
    m, rb = scene_config.ball_mass, scene_config.r_ball
    inertia = contact.ball_inertia * m * rb**2
    xml = f"""
<mujoco model="bandprec_catching_contact">
  <option timestep="{contact.timestep}" gravity="0 0 -9.81" integrator="Euler" cone="elliptic"/>
  <default>
    <geom condim="6" solref="{tc:.9g} {zeta:.9g}" solimp="0.99 0.99 0.001"
          friction="{contact.friction} {contact.torsional_friction} {contact.rolling_friction}"/>
  </default>
  <worldbody>
    <body name="bat" gravcomp="1">
      <freejoint name="bat"/>
      <inertial pos="0 0 0" mass="10" diaginertia="0.1 0.1 0.1"/>
      {"".join(capsules)}
    </body>
    <body name="ball">
      <freejoint name="ball"/>
      <inertial pos="0 0 0" mass="{m}" diaginertia="{inertia} {inertia} {inertia}"/>
      <geom name="ball" type="sphere" size="{rb}"/>
    </body>
  </worldbody>
</mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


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
        return int((self.verdict != NOT_SERVED).sum())

    @property
    def success_rate(self) -> float:
        """Caught / served (0 if none was served)."""
        return float((self.verdict == CAUGHT).sum() / self.served) if self.served else 0.0

    def counts(self) -> dict[str, int]:
        return {v: int((self.verdict == v).sum()) for v in (CAUGHT, BOUNCED, MISSED, NOT_SERVED)}


class Simulator:
    """The MuJoCo model and data, and the Pinocchio scene for the bat's forward kinematics."""

    def __init__(self, scene_config: SceneConfig, contact: ContactConfig) -> None:
        self.mj = _mujoco()
        self.contact = contact
        self.scene_config = scene_config
        self.model = contact_model(scene_config, contact)
        self.data = self.mj.MjData(self.model)
        self.pin_model = scene(scene_config)
        self.pin_data = self.pin_model.createData()
        self.bat_frame = self.pin_model.getFrameId(BAT_FRAME)
        self.ball_frame = self.pin_model.getFrameId(BALL_FRAME)
        self.ball_body = self.model.body("ball").id
        self.bat_body = self.model.body("bat").id
        self.ball_geom = self.model.geom("ball").id

    def poses(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bat position, rotation and ball-seat position f(q) for configurations ``[S, D]``."""
        pos, rot, seat = np.empty((len(q), 3)), np.empty((len(q), 3, 3)), np.empty((len(q), 3))
        for s, qs in enumerate(q):
            pin.forwardKinematics(self.pin_model, self.pin_data, qs)
            bat = pin.updateFramePlacement(self.pin_model, self.pin_data, self.bat_frame)
            pos[s], rot[s] = bat.translation, bat.rotation
            seat[s] = pin.updateFramePlacement(self.pin_model, self.pin_data, self.ball_frame).translation
        return pos, rot, seat


def joint_path(q: np.ndarray, q_start: np.ndarray, dt: float, times: np.ndarray) -> np.ndarray:
    """q(t) of a velocity-commanded execution: linear between knots (eq. 4), at rest before 0 and after T."""
    knots = np.concatenate([q_start[None], q], axis=0)  # knots 0..T
    s = np.clip(times / dt, 0.0, len(q))
    i = np.minimum(np.floor(s).astype(int), len(q) - 1)
    frac = (s - i)[:, None]
    return knots[i] * (1 - frac) + knots[i + 1] * frac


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
    """Simulate one planned throw: the bat follows q (knots 1..T after q_start), then rests for ``hold``."""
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
    times = t0 + c.timestep * np.arange(int(math.ceil((t_end + c.hold - t0) / c.timestep)) + 1)
    bat_pos, bat_rot, _ = sim.poses(joint_path(q, q_start, dt, times))
    pb, vb = flight(torch.from_numpy(p0), torch.from_numpy(v0), torch.tensor(t0, dtype=torch.float64))
    return drive(sim, times, bat_pos, bat_rot, pb.numpy(), vb.numpy(), t_end, seat, record)


def simulate(
    plan: Plan,
    contact: ContactConfig = ContactConfig(),
    scene_config: SceneConfig | None = None,
    record: bool = False,
    workers: int = 0,
) -> SimulationResult:
    """Simulate every throw of a :class:`~bandprec_catching.planner.Plan` (its ``p0``, ``v0``, ``q``).

    ``scene_config``: the simulated geometry (default: the plan's own, ``plan.scene``).
    ``workers`` > 1 splits the throws over that many processes (same results, in the Plan's order).
    """
    scene_config = plan.scene if scene_config is None else scene_config
    n = len(plan.q)
    if workers > 1 and n > 1:
        return _simulate_in_parallel(plan, contact, scene_config, record, workers)
    sim = Simulator(scene_config, contact)
    verdict = np.full(n, NOT_SERVED, dtype=object)
    touched = np.zeros(n, dtype=bool)
    first, speed, normal, offset, off_axis = (np.zeros(n) for _ in range(5))
    recordings: list[Recording | None] = []
    for i in range(n):
        out = simulate_one(sim, plan.q[i], plan.q_start, plan.dt, plan.p0[i], plan.v0[i], record) if plan.ok[i] else None
        if out is not None:
            verdict[i], touched[i] = out.verdict, out.verdict != MISSED
            first[i], speed[i], normal[i] = out.first_contact, out.impact_speed, out.impact_normal_speed
            offset[i], off_axis[i] = out.final_offset, out.contact_offset
        if record:
            recordings.append(out.recording if out is not None else None)
    return SimulationResult(verdict.astype(str), touched, first, speed, normal, offset, off_axis, recordings)


def subset(plan: Plan, index: np.ndarray) -> Plan:
    """The plan of the throws ``index`` only."""
    return dataclasses.replace(
        plan, q=plan.q[index], t_catch=plan.t_catch[index], p_catch=plan.p_catch[index],
        v_catch=plan.v_catch[index], ok=plan.ok[index], p0=plan.p0[index], v0=plan.v0[index],
    )


def _simulate_in_parallel(
    plan: Plan, contact: ContactConfig, scene_config: SceneConfig, record: bool, workers: int
) -> SimulationResult:
    """Contiguous shares of the throws in ``workers - 1`` helper processes and this one."""
    from bandprec.workers import BatchWorkers

    pool = BatchWorkers(_simulate_job, workers - 1)
    index = np.arange(len(plan.q))
    try:
        shares = pool.shares(len(index))
        jobs = [(subset(plan, index[share]), contact, scene_config, record) for share in shares]
        for k, job in enumerate(jobs[:-1]):
            pool.submit(k, job)
        last = _simulate_job(jobs[-1])
        parts = [pool.result(k) for k in range(len(jobs) - 1)] + [last]
    finally:
        pool.close()
    fields = ("verdict", "touched", "first_contact", "impact_speed", "impact_normal_speed", "final_offset", "contact_offset")
    return SimulationResult(
        *(np.concatenate([getattr(r, f) for r in parts]) for f in fields),
        recordings=[rec for r in parts for rec in r.recordings],
    )


def _simulate_job(job: tuple[Plan, ContactConfig, SceneConfig, bool]) -> SimulationResult:
    plan, contact, scene_config, record = job
    return simulate(plan, contact, scene_config, record)


def _drop(model, speed: float, phase: float = 0.0) -> float:
    """Rebound/impact speed of the ball dropped straight onto the top of capsule 0 of a static, level bat
    (no gravity); the first contact falls ``phase`` of a physics step after a step begins."""
    mj = _mujoco()
    d = mj.MjData(model)
    mj.mj_forward(model, d)
    h = model.opt.timestep
    geom = model.geom("bat0").id
    top = d.geom_xpos[geom] + np.array([0.0, 0.0, model.geom_size[geom][0]])
    gap = speed * h * (4 + phase)
    d.qpos[7:10] = top + np.array([0.0, 0.0, model.geom_size[model.geom("ball").id][0] + gap])
    d.qvel[8] = -speed
    model.opt.gravity[:] = 0.0
    for _ in range(int(0.05 / h)):
        d.qpos[:7], d.qvel[:6] = (0, 0, 0, 1, 0, 0, 0), 0.0
        mj.mj_step(model, d)
        if d.ncon == 0 and d.qvel[8] > 0:
            return float(d.qvel[8]) / speed
    return 0.0


def _rebound(tc: float, zeta: float, contact_time: float, timestep: float, segments: int) -> float:
    """The mean rebound over the first-contact phases at 2 m/s."""
    contact = ContactConfig(restitution=0.5, contact_time=contact_time, timestep=timestep, segments=segments)
    return float(np.mean([_drop(_model_xml(SceneConfig(), contact, tc, zeta), 2.0, f) for f in _PHASES]))


def measure_restitution(contact: ContactConfig = ContactConfig(), speed: float = 2.0) -> float:
    """Rebound/impact speed of the ball dropped straight onto one capsule of a static, level bat,
    averaged over where within a physics step the contact begins."""
    return float(np.mean([_drop(contact_model(SceneConfig(), contact), speed, f) for f in _PHASES]))

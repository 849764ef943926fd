"""The ball–bat contact model for MuJoCo and its calibration.

Contact parameters (:class:`ContactConfig`, docs/simulation.md): restitution 0.3, 4 ms
contact time, sliding friction 0.5, rolling friction 0.5 mm. The paper assumes an
inelastic impact ("some kinetic energy can be absorbed on impact", eq. 17); an 80 mm,
57 g ball is a light foam ball, not a tennis ball. MuJoCo's soft contact is a
mass-normalised spring-damper (``solref`` = time constant, damping ratio ζ); ζ is
calibrated so that a straight drop onto the bat rebounds with the set restitution
(averaged over where within a physics step the contact begins). :func:`contact_model`
writes the MJCF of the bat (a ring of capsules) and the ball.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import math
import numbers
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from bandprec_catching.scene import SceneConfig

__all__ = ["CONES", "ContactConfig", "contact_model", "measure_restitution", "require_extra", "require_mujoco"]


def require_extra(module: str, extra: str, purpose: str) -> ModuleType:
    """``import module``, or an ``ImportError`` saying that ``purpose`` needs the plugin's ``extra``."""
    try:
        return importlib.import_module(module)
    except ImportError:  # pragma: no cover - the extras are part of the dev set-up
        raise ImportError(f"{purpose}: pip install 'bandprec-catching[{extra}]'") from None


def require_mujoco() -> ModuleType:
    """The ``mujoco`` module; an ``ImportError`` that says how to install it if it is missing."""
    return require_extra("mujoco", "sim", "the contact simulation needs MuJoCo")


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
    cone: str = "elliptic"  #: MuJoCo's friction cone: elliptic, or pyramidal (MuJoCo's own default)
    bat_delay: float = 0.0  #: s, the bat's timing error: it runs its plan this much late (< 0: early)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # NaN passes every comparison below, and an infinite hold never ends
            value = getattr(self, f.name)
            if f.name == "cone":
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise ValueError(f"contact setting {f.name} must be a finite number, got {value!r}")
        if not 0.0 < self.restitution < 1.0:
            raise ValueError(f"restitution must lie in (0, 1), got {self.restitution!r}")
        if not self.contact_time >= 8 * self.timestep:
            raise ValueError(
                f"contact_time {self.contact_time} s needs at least 8 physics steps: timestep ≤ {self.contact_time / 8} s"
            )
        for name in ("friction", "torsional_friction", "rolling_friction"):
            if getattr(self, name) < 0:
                raise ValueError(f"contact setting {name} must be ≥ 0, got {getattr(self, name)!r}")
        if self.ball_inertia <= 0:
            raise ValueError(f"contact setting ball_inertia must be > 0, got {self.ball_inertia!r}")
        if not isinstance(self.segments, numbers.Integral):
            raise ValueError(f"contact setting segments must be a whole number, got {self.segments!r}")
        if self.segments < 8 or self.hold < 0 or self.seat_tolerance <= 0:
            raise ValueError("segments must be ≥ 8, hold ≥ 0 and seat_tolerance > 0")
        if min(self.timestep, self.rest_speed, self.approach) <= 0:
            raise ValueError("timestep, rest_speed and approach must be positive")
        if self.cone not in CONES:
            raise ValueError(f"cone must be one of {', '.join(CONES)}, got {self.cone!r}")
        if not abs(self.bat_delay) <= 0.1:
            raise ValueError(f"bat_delay must lie within ±0.1 s, got {self.bat_delay!r}")

    @property
    def solref(self) -> tuple[float, float]:
        """MuJoCo's (time constant, damping ratio ζ), ζ calibrated so that :func:`measure_restitution` gives ``restitution``."""
        zeta = _calibrated_damping_ratio(self.restitution, self.contact_time, self.timestep, self.segments)
        return _time_constant(zeta, self.contact_time), zeta


#: MuJoCo's friction cones.
CONES = ("elliptic", "pyramidal")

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


def contact_model(scene_config: SceneConfig = SceneConfig(), contact: ContactConfig = ContactConfig()) -> Any:
    """The MuJoCo model: body ``bat`` (a ring of capsules about its z axis, the torus of Sec. 5.1) and ``ball``.

    Both are free bodies; the bat's origin is the torus centre (the Pinocchio frame ``bat``).
    The capsules' chords touch the torus's centre circle at their midpoints, so a seated ball
    rests exactly at f(q) without penetration; their ends lie R(1/cos(π/n) − 1) outside it
    (0.23 mm for n = 32).
    """
    return _model_xml(scene_config, contact, *contact.solref)


def _model_xml(scene_config: SceneConfig, contact: ContactConfig, tc: float, zeta: float) -> Any:
    """The MuJoCo model of :func:`contact_model` with the contact spring's time constant ``tc`` and damping ratio ``zeta``."""
    mujoco = require_mujoco()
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
  <option timestep="{contact.timestep}" gravity="0 0 -9.81" integrator="Euler" cone="{contact.cone}"/>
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


def _drop(model: Any, speed: float, phase: float = 0.0) -> float:
    """Rebound/impact speed of the ball dropped straight onto the top of capsule 0 of a static, level bat
    (no gravity); the first contact falls ``phase`` of a physics step after a step begins."""
    mj = require_mujoco()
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

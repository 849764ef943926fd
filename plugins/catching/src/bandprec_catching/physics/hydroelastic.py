"""A second, independent physics engine: Drake's hydroelastic contact (the ``drake`` extra, docs/simulation.md).

The ball is a compliant hydroelastic sphere (pressure p = E·e, e the extent: 0 on its surface, 1 at its
centre), the bat the ring of :attr:`ContactConfig.segments` rigid hydroelastic capsules that MuJoCo uses
(their chords touch the torus's centre circle). Normal dissipation is Hunt–Crossley's, f = f_e (1 + d·ṡ),
with d bisected so that a straight drop onto the bat rebounds with :attr:`ContactConfig.restitution`
(:func:`measure_restitution_drake`); the modulus E is set so that the contact lasts about
:attr:`ContactConfig.contact_time`. Friction is Coulomb's, static = dynamic = :attr:`ContactConfig.friction`;
Drake has no torsional or rolling friction coefficients (a hydroelastic patch has area, so it resists
spinning by itself, and the Hunt–Crossley pressure makes a rolling ball lose energy).

The plant is discrete (SAP, Drake's ``lagged`` approximation, which keeps Hunt–Crossley dissipation) with the
step :attr:`ContactConfig.timestep`; the bat is a free, heavy, gravity-free body whose state is set to the plan
at every step, as in :func:`bandprec_catching.physics.driver.drive`, whose bookkeeping (:class:`~.driver.StepLog`) it shares.
"""

from __future__ import annotations

import functools
import importlib
import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from bandprec_catching.physics.contact import ContactConfig, require_extra
from bandprec_catching.physics.driver import BatKinematics, Outcome, StepLog, bat_velocities
from bandprec_catching.scene import SceneConfig

__all__ = [
    "BALL_RESOLUTION",
    "BAT_RESOLUTION",
    "DrakeSimulator",
    "contact_duration_drake",
    "hydroelastic_modulus",
    "measure_restitution_drake",
    "require_drake",
]

#: m, the edge length of the ball's tetrahedral pressure mesh (Drake's resolution hint).
BALL_RESOLUTION = 0.01
#: m, the edge length of the capsules' surface meshes.
BAT_RESOLUTION = 0.005
#: Pa: the modulus with which the calibrated (e = 0.3) drop at 2 m/s lasts :data:`_REFERENCE_TIME`.
_REFERENCE_MODULUS = 1.0e7
_REFERENCE_TIME = 0.0062
#: Phases of the first contact within a physics step that the calibration averages over.
_PHASES = (0.0, 0.25, 0.5, 0.75)
_BAT_MASS = 10.0  #: kg; with an isotropic inertia of 0.1 kg m² like MuJoCo's bat


def require_drake() -> ModuleType:
    """The ``pydrake`` module; an ``ImportError`` that says how to install it if it is missing."""
    require_extra("pydrake.multibody.plant", "drake", "the hydroelastic simulation needs Drake")
    return importlib.import_module("pydrake")


def hydroelastic_modulus(contact: ContactConfig) -> float:
    """Pa: the ball's hydroelastic modulus E. Its force grows as the square of the penetration, so the
    contact time goes as E^(-1/3); E is scaled from a measured reference to give ``contact.contact_time``."""
    return _REFERENCE_MODULUS * (_REFERENCE_TIME / contact.contact_time) ** 3


@dataclass
class _World:
    """A built Drake diagram: the plant, its context, the ball and the bat, their slices of the state x = (q, v)."""

    diagram: Any
    plant: Any
    context: Any
    ball_q: slice  #: (w, x, y, z, position)
    ball_v: slice  #: (angular, linear) velocity, world axes
    bat_q: slice
    bat_v: slice
    x0: np.ndarray


def _build(
    scene_config: SceneConfig, contact: ContactConfig, dissipation: float, gravity: bool = True,
    capsules: tuple[int, ...] | None = None,
) -> _World:
    """The ball and the ring of capsules (bat frame = torus centre, axis z) in a discrete hydroelastic plant;
    ``capsules``: only these of the ring (default: all)."""
    require_drake()
    from pydrake.geometry import (
        AddCompliantHydroelasticProperties,
        AddContactMaterial,
        AddRigidHydroelasticProperties,
        Capsule,
        ProximityProperties,
        Sphere,
    )
    from pydrake.math import RigidTransform, RotationMatrix
    from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
    from pydrake.multibody.tree import SpatialInertia, UnitInertia
    from pydrake.systems.framework import DiagramBuilder

    builder = DiagramBuilder()
    config = MultibodyPlantConfig(
        time_step=contact.timestep, contact_model="hydroelastic", discrete_contact_approximation="lagged",
        use_sampled_output_ports=False, contact_surface_representation="polygon",
    )
    plant, _ = AddMultibodyPlant(config, builder)
    bat_instance, ball_instance = plant.AddModelInstance("bat"), plant.AddModelInstance("ball")
    bat = plant.AddRigidBody("bat", bat_instance, SpatialInertia(_BAT_MASS, np.zeros(3), UnitInertia(0.01, 0.01, 0.01)))
    k = contact.ball_inertia * scene_config.r_ball**2
    ball = plant.AddRigidBody("ball", ball_instance, SpatialInertia(scene_config.ball_mass, np.zeros(3), UnitInertia(k, k, k)))
    friction = CoulombFriction(contact.friction, contact.friction)
    n, big_r = contact.segments, scene_config.r_major
    length = 2 * big_r * math.tan(math.pi / n)  # the chord of radius R / cos(π/n) whose midpoint lies at R
    for i in range(n) if capsules is None else capsules:
        a = 2 * math.pi * (i + 0.5) / n
        tangent = np.array([-math.sin(a), math.cos(a), 0.0])
        axes = np.column_stack([np.array([0.0, 0.0, 1.0]), np.cross(tangent, [0.0, 0.0, 1.0]), tangent])
        pose = RigidTransform(RotationMatrix(axes), [big_r * math.cos(a), big_r * math.sin(a), 0.0])
        props = ProximityProperties()
        AddRigidHydroelasticProperties(BAT_RESOLUTION, props)
        AddContactMaterial(dissipation, None, friction, props)
        plant.RegisterCollisionGeometry(bat, pose, Capsule(scene_config.r_minor, length), f"bat{i}", props)
    props = ProximityProperties()
    AddCompliantHydroelasticProperties(BALL_RESOLUTION, hydroelastic_modulus(contact), props)
    AddContactMaterial(dissipation, None, friction, props)
    plant.RegisterCollisionGeometry(ball, RigidTransform(), Sphere(scene_config.r_ball), "ball", props)
    plant.set_gravity_enabled(bat_instance, False)
    plant.set_gravity_enabled(ball_instance, gravity)
    plant.Finalize()
    diagram = builder.Build()
    root = diagram.CreateDefaultContext()
    context = plant.GetMyMutableContextFromRoot(root)
    nq = plant.num_positions()

    def slices(body: Any) -> tuple[slice, slice]:
        q, v = body.floating_positions_start(), nq + body.floating_velocities_start_in_v()
        return slice(q, q + 7), slice(v, v + 6)

    (ball_q, ball_v), (bat_q, bat_v) = slices(ball), slices(bat)
    x0 = plant.GetPositionsAndVelocities(context).copy()
    return _World(diagram, plant, context, ball_q, ball_v, bat_q, bat_v, x0)


def _drop(world: _World, scene_config: SceneConfig, contact: ContactConfig, speed: float, phase: float) -> tuple[float, float]:
    """Rebound/impact speed and contact duration of the ball dropped straight onto the top of capsule 0 of a
    static, level bat in a gravity-free ``world``; the first contact falls ``phase`` of a physics step in."""
    h, n = contact.timestep, contact.segments
    a = math.pi / n
    top = np.array([scene_config.r_major * math.cos(a), scene_config.r_major * math.sin(a), scene_config.r_minor])
    x = world.x0.copy()
    x[world.ball_q] = [1.0, 0.0, 0.0, 0.0, *(top + [0.0, 0.0, scene_config.r_ball + speed * h * (4 + phase)])]
    x[world.ball_v] = [0.0, 0.0, 0.0, 0.0, 0.0, -speed]
    port, first = world.plant.get_contact_results_output_port(), None
    for k in range(int(0.05 / h)):
        x[world.bat_q], x[world.bat_v] = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 0.0
        world.context.SetDiscreteState(x)
        touching = port.Eval(world.context).num_hydroelastic_contacts() > 0
        vz = x[world.ball_v][5]
        if touching and first is None:
            first = k
        if first is not None and not touching and vz > 0:
            return float(vz) / speed, (k - first) * h
        x = world.plant.EvalUniquePeriodicDiscreteUpdate(world.context).value().copy()
    return 0.0, 0.0


def _drops(contact: ContactConfig, dissipation: float, speed: float) -> tuple[float, float]:
    """Mean rebound and contact duration over the first-contact phases (default scene)."""
    n = contact.segments  # the ball reaches the capsules next to capsule 0 (its footprint is ≈ 30 mm wide)
    world = _build(SceneConfig(), contact, dissipation, gravity=False, capsules=tuple(i % n for i in range(-2, 3)))
    runs = [_drop(world, SceneConfig(), contact, speed, f) for f in _PHASES]
    return float(np.mean([e for e, _ in runs])), float(np.mean([t for _, t in runs]))


@functools.lru_cache(maxsize=64)
def _calibrated_dissipation(contact: ContactConfig) -> float:
    """s/m: Hunt–Crossley's d, bisected (on a log scale) until the 2 m/s drop rebounds with ``contact.restitution``.
    The discrete step dissipates by itself; a restitution above what d = 0 gives is refused."""
    key = _calibration_key(contact)
    elastic, _ = _drops(key, 0.0, 2.0)
    if contact.restitution >= elastic:
        raise ValueError(
            f"restitution {contact.restitution} is above the {elastic:.3f} that Drake's discrete step of "
            f"{contact.timestep} s gives without dissipation: shorten timestep"
        )
    lo, hi = 0.0, 1.0
    while _drops(key, hi, 2.0)[0] > contact.restitution:
        lo, hi = hi, 4 * hi
    for _ in range(12):
        d = (lo + hi) / 2
        lo, hi = (d, hi) if _drops(key, d, 2.0)[0] > contact.restitution else (lo, d)
    return (lo + hi) / 2


def _calibration_key(contact: ContactConfig) -> ContactConfig:
    """The settings the drop depends on (so that others share a calibration)."""
    return ContactConfig(
        restitution=contact.restitution, contact_time=contact.contact_time, timestep=contact.timestep,
        segments=contact.segments, friction=contact.friction, ball_inertia=contact.ball_inertia,
    )


def measure_restitution_drake(contact: ContactConfig = ContactConfig(), speed: float = 2.0) -> float:
    """Rebound/impact speed of the ball dropped straight onto one capsule of a static, level bat in Drake,
    averaged over where within a physics step the contact begins."""
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed!r}")
    return _drops(contact, _calibrated_dissipation(_calibration_key(contact)), speed)[0]


def contact_duration_drake(contact: ContactConfig = ContactConfig(), speed: float = 2.0) -> float:
    """s: how long that drop's contact lasts (steps in contact × timestep, averaged over the phases)."""
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed!r}")
    return _drops(contact, _calibrated_dissipation(_calibration_key(contact)), speed)[1]


class DrakeSimulator:
    """The Drake engine: a discrete hydroelastic plant, and the bat's kinematics (:class:`~.driver.BatKinematics`);
    the interface of :class:`~.driver.Simulator`."""

    engine = "drake"

    def __init__(self, scene_config: SceneConfig, contact: ContactConfig) -> None:
        self.contact = contact
        self.scene_config = scene_config
        self.dissipation = _calibrated_dissipation(_calibration_key(contact))
        self.world = _build(scene_config, contact, self.dissipation)
        self.poses = BatKinematics(scene_config)

    def drive(
        self, times: np.ndarray, bat_pos: np.ndarray, bat_rot: np.ndarray,
        ball_position: np.ndarray, ball_velocity: np.ndarray, t_end: float, seat: np.ndarray, record: bool = False,
    ) -> Outcome:
        """:func:`~.driver.drive` in Drake: the bat is set to pose k and the velocity that carries it to pose k + 1
        at every step; the contacts of state k decide the first contact."""
        w, c = self.world, self.contact
        steps = len(times) - 1
        if not (len(bat_pos) == len(bat_rot) == steps + 1 and steps >= 0):
            raise ValueError(f"times, bat_pos and bat_rot must have one row per step, got {len(times)}, "
                             f"{len(bat_pos)} and {len(bat_rot)}")
        quaternion = Rotation.from_matrix(bat_rot).as_quat(scalar_first=True)
        velocity = bat_velocities(bat_pos, bat_rot, c.timestep)
        omega = np.einsum("sij,sj->si", bat_rot, velocity[:, 3:])  # Drake's free body: angular velocity in world axes
        bat_state = np.concatenate([quaternion, bat_pos], axis=1), np.concatenate([omega, velocity[:, :3]], axis=1)
        log = StepLog(c, times, bat_pos, bat_rot, velocity, t_end, seat, record)
        port = w.plant.get_contact_results_output_port()
        x = w.x0.copy()
        x[w.ball_q] = [1.0, 0.0, 0.0, 0.0, *ball_position]
        x[w.ball_v] = [0.0, 0.0, 0.0, *ball_velocity]
        for k in range(steps + 1):
            x[w.bat_q], x[w.bat_v] = bat_state[0][k], bat_state[1][k]
            w.context.SetDiscreteState(x)
            log.ball(k, x[w.ball_q][4:], x[w.ball_v][3:])
            results = port.Eval(w.context)  # the contacts of state k (the step below reuses their solve)
            if k < steps:
                x = w.plant.EvalUniquePeriodicDiscreteUpdate(w.context).value().copy()
                log.bat_moved(k, x[w.bat_q][4:], x[w.bat_q][:4])
            log.touch(k, results.num_hydroelastic_contacts() > 0, lambda r=results: _first_contact(r))
            if log.done(k):
                break
        return log.outcome(x[w.ball_v][3:])


def _first_contact(results: Any) -> tuple[np.ndarray, np.ndarray]:
    """The centroid and area-weighted mean normal of the first contact patch (world frame)."""
    surface = results.hydroelastic_contact_info(0).contact_surface()
    normal = sum(surface.area(f) * np.asarray(surface.face_normal(f)) for f in range(surface.num_faces()))
    return np.asarray(surface.centroid()), normal / np.linalg.norm(normal)

"""Does the ball stay in the bat? A MuJoCo contact simulation of planned catches, many plans at a time.

The paper could only replay plans kinematically (Sec. 5.5). :func:`simulate` runs every served
throw of a :class:`~bandprec_catching.planner.Plan`, in this process or split over worker
processes. The pieces: :mod:`~bandprec_catching.contact` (the contact model, :class:`ContactConfig`
and its calibration), :mod:`~bandprec_catching.driver` (one throw: the bat driven along the plan, the
verdicts, the result types) and :mod:`~bandprec_catching.interpolation` (q(t), :func:`joint_path`);
their public names are re-exported here.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .contact import ContactConfig, contact_model, measure_restitution
from .driver import (
    BOUNCED,
    CAUGHT,
    MISSED,
    NOT_SERVED,
    Outcome,
    Recording,
    SimulationResult,
    Simulator,
    drive,
    simulate_one,
)
from .interpolation import joint_path
from .planner import Plan
from .scene import SceneConfig

__all__ = [
    "CAUGHT",
    "BOUNCED",
    "ENGINES",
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
    "make_simulator",
    "measure_restitution",
    "simulate",
    "simulate_one",
    "subset",
]


#: The physics engines: MuJoCo (soft contact, the default) and Drake (hydroelastic contact, the ``drake`` extra).
ENGINES = ("mujoco", "drake")


def make_simulator(engine: str, scene_config: SceneConfig, contact: ContactConfig) -> Simulator:
    """The simulator of ``engine`` (one of :data:`ENGINES`) for this scene and contact."""
    if engine == "mujoco":
        return Simulator(scene_config, contact)
    if engine == "drake":
        from .hydroelastic import DrakeSimulator

        return DrakeSimulator(scene_config, contact)
    raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")


def simulate(
    plan: Plan,
    contact: ContactConfig = ContactConfig(),
    scene_config: SceneConfig | None = None,
    record: bool = False,
    workers: int = 0,
    engine: str = "mujoco",
) -> SimulationResult:
    """Simulate every served throw of a :class:`~bandprec_catching.planner.Plan` (its ``p0``, ``v0``, ``q``),
    the ones that are not ``ok`` too (their verdict shows what the flag predicts); the others are "not served".

    ``scene_config``: the simulated geometry (default: the plan's own, ``plan.scene``).
    ``workers`` > 1 splits the throws over that many processes (same results, in the Plan's order).
    ``engine``: one of :data:`ENGINES`.
    """
    scene_config = plan.scene if scene_config is None else scene_config
    n = len(plan.q)
    if workers > 1 and n > 1:
        return _simulate_in_parallel(plan, contact, scene_config, record, workers, engine)
    sim = make_simulator(engine, scene_config, contact)
    served = plan.ok if plan.served is None else plan.served  # plans that are not ok are simulated too
    verdict = np.full(n, NOT_SERVED, dtype=object)
    touched = np.zeros(n, dtype=bool)
    first, speed, normal, offset, off_axis = (np.zeros(n) for _ in range(5))
    recordings: list[Recording | None] = []
    for i in range(n):
        out = simulate_one(sim, plan.q[i], plan.q_start, plan.dt, plan.p0[i], plan.v0[i], record) if served[i] else None
        if out is not None:
            verdict[i], touched[i] = out.verdict, out.verdict != MISSED
            first[i], speed[i], normal[i] = out.first_contact, out.impact_speed, out.impact_normal_speed
            offset[i], off_axis[i] = out.final_offset, out.contact_offset
        if record:
            recordings.append(out.recording if out is not None else None)
    return SimulationResult(verdict.astype(str), touched, first, speed, normal, offset, off_axis, recordings)


def subset(plan: Plan, index: np.ndarray) -> Plan:
    """The plan of the throws ``index`` only."""
    per_throw = ("q", "t_catch", "p_catch", "v_catch", "ok", "p0", "v0", "refined", "served", "catch_error", "reason")
    return dataclasses.replace(
        plan, **{name: getattr(plan, name)[index] for name in per_throw if getattr(plan, name) is not None}
    )


def _simulate_in_parallel(
    plan: Plan, contact: ContactConfig, scene_config: SceneConfig, record: bool, workers: int, engine: str
) -> SimulationResult:
    """Contiguous shares of the throws in ``workers - 1`` helper processes and this one."""
    from bandprec.workers import BatchWorkers

    pool = BatchWorkers(_simulate_job, workers - 1)
    index = np.arange(len(plan.q))
    try:
        shares = pool.shares(len(index))
        jobs = [(subset(plan, index[share]), contact, scene_config, record, engine) for share in shares]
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


def _simulate_job(job: tuple[Plan, ContactConfig, SceneConfig, bool, str]) -> SimulationResult:
    """One worker's share: :func:`simulate` of a sub-plan (module level, so that it pickles)."""
    plan, contact, scene_config, record, engine = job
    return simulate(plan, contact, scene_config, record, engine=engine)

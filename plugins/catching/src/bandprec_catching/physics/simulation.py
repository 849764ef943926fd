"""Does the ball stay in the bat? A MuJoCo contact simulation of planned catches, many plans at a time.

The paper could only replay plans kinematically (Sec. 5.5). :func:`simulate` runs every served throw of a
:class:`~bandprec_catching.plan.planner.Plan`, in this process or split over worker processes (in chunks of
:data:`CHUNK` throws, with progress reports); :func:`simulate_settings` runs several contact settings in one
pool (the envelope, :mod:`~bandprec_catching.physics.envelope`). The pieces:
:mod:`~bandprec_catching.physics.contact` (the contact model, :class:`ContactConfig` and its calibration),
:mod:`~bandprec_catching.physics.driver` (one throw: the bat driven along the plan, the verdicts, the result
types) and :mod:`~bandprec_catching.interpolation` (q(t), :func:`joint_path`);
their public names are re-exported here.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence

import numpy as np

from bandprec._native.kernels import usable_cores
from bandprec_catching.interpolation import joint_path
from bandprec_catching.physics.contact import ContactConfig, contact_model, measure_restitution
from bandprec_catching.physics.driver import (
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
from bandprec_catching.plan.planner import Plan
from bandprec_catching.scene import SceneConfig

__all__ = [
    "CAUGHT",
    "BOUNCED",
    "ENGINES",
    "MISSED",
    "NOT_SERVED",
    "CHUNK",
    "ContactConfig",
    "Progress",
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
    "simulate_settings",
    "subset",
    "usable_cores",
]


#: The physics engines: MuJoCo (soft contact, the default) and Drake (hydroelastic contact, the ``drake`` extra).
ENGINES = ("mujoco", "drake")


def make_simulator(engine: str, scene_config: SceneConfig, contact: ContactConfig) -> Simulator:
    """The simulator of ``engine`` (one of :data:`ENGINES`) for this scene and contact."""
    if engine == "mujoco":
        return Simulator(scene_config, contact)
    if engine == "drake":
        from bandprec_catching.physics.hydroelastic import DrakeSimulator

        return DrakeSimulator(scene_config, contact)
    raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")


#: Throws per job of a parallel simulation (and per progress report) in MuJoCo; Drake's throws (tens of
#: seconds each) go one per job, well within a worker's reply timeout.
CHUNK = 25

#: Progress callback: (throws simulated so far, throws in all).
Progress = Callable[[int, int], None]




def simulate(
    plan: Plan,
    contact: ContactConfig = ContactConfig(),
    scene_config: SceneConfig | None = None,
    record: bool = False,
    workers: int = 0,
    engine: str = "mujoco",
    progress: Progress | None = None,
) -> SimulationResult:
    """Simulate every served throw of a :class:`~bandprec_catching.plan.planner.Plan` (its ``p0``, ``v0``, ``q``),
    the ones that are not ``ok`` too (their verdict shows what the flag predicts); the others are "not served".

    ``scene_config``: the simulated geometry (default: the plan's own, ``plan.scene``).
    ``workers`` > 1 splits the throws over that many processes (same results, in the Plan's order).
    ``engine``: one of :data:`ENGINES`. ``progress(done, total)`` is called as throws finish.
    """
    return simulate_settings(plan, [(contact, scene_config)], record, workers, engine, progress)[0]


def simulate_settings(
    plan: Plan,
    settings: Sequence[tuple[ContactConfig, SceneConfig | None]],
    record: bool = False,
    workers: int = 0,
    engine: str = "mujoco",
    progress: Progress | None = None,
) -> list[SimulationResult]:
    """:func:`simulate` of the same plan under several (contact, scene) settings, one result each, all
    throws of all settings shared out over ``workers`` processes in one pool (``bandprec simulate`` caps them at
    :func:`usable_cores`: more processes than cores only compete for them)."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be a non-negative integer, got {workers!r}")
    n = len(plan.q)
    served = plan.ok if plan.served is None else plan.served  # plans that are not ok are simulated too
    size = CHUNK if engine == "mujoco" else 1
    chunks = [np.arange(i, min(i + size, n)) for i in range(0, n, size)]
    jobs = [
        (subset(plan, idx), served[idx], contact, plan.scene if scene is None else scene, record, engine)
        for contact, scene in settings for idx in chunks
    ]
    total, done = n * len(settings), 0
    parts: list[SimulationResult | None] = [None] * len(jobs)
    if workers > 1 and len(jobs) > 1:
        from bandprec.layer.workers import BatchWorkers

        # helper processes started as `python -m` (no fork of torch's threads, no re-import of __main__);
        # each round gives one chunk to every helper and one to this process
        pool = BatchWorkers(_simulate_job, min(workers, len(jobs)) - 1)
        try:
            for first in range(0, len(jobs), pool.workers + 1):
                round_ = range(first, min(first + pool.workers + 1, len(jobs)))
                for k, j in enumerate(round_[:-1]):
                    pool.submit(k, jobs[j])
                parts[round_[-1]] = _simulate_job(jobs[round_[-1]])
                for k, j in enumerate(round_[:-1]):
                    parts[j] = pool.result(k)
                done += sum(len(jobs[j][1]) for j in round_)
                if progress is not None:
                    progress(done, total)
        finally:
            pool.close()
    else:
        for j, job in enumerate(jobs):
            parts[j] = _simulate_job(job)
            done += len(job[1])
            if progress is not None:
                progress(done, total)
    per = len(chunks)
    return [_concatenate(parts[k * per:(k + 1) * per]) for k in range(len(settings))]


def subset(plan: Plan, index: np.ndarray) -> Plan:
    """The plan of the throws ``index`` only."""
    per_throw = ("q", "t_catch", "p_catch", "v_catch", "ok", "p0", "v0", "refined", "served", "catch_error", "reason")
    return dataclasses.replace(
        plan, **{name: getattr(plan, name)[index] for name in per_throw if getattr(plan, name) is not None}
    )


_FIELDS = ("verdict", "touched", "first_contact", "impact_speed", "impact_normal_speed", "final_offset", "contact_offset")


def _concatenate(parts: Sequence[SimulationResult | None]) -> SimulationResult:
    """The results of consecutive shares of the throws as one."""
    real = [r for r in parts if r is not None]
    if not real:
        return SimulationResult(*(np.zeros(0, dtype=str if f == "verdict" else bool if f == "touched" else float)
                                  for f in _FIELDS))
    return SimulationResult(
        *(np.concatenate([getattr(r, f) for r in real]) for f in _FIELDS),
        recordings=[rec for r in real for rec in r.recordings],
    )


@functools.lru_cache(maxsize=4)
def _simulator(engine: str, scene_config: SceneConfig, contact: ContactConfig) -> Simulator:
    """One simulator per setting and process (its model is built and calibrated once)."""
    return make_simulator(engine, scene_config, contact)


def _simulate_job(job: tuple[Plan, np.ndarray, ContactConfig, SceneConfig, bool, str]) -> SimulationResult:
    """One share of the throws under one setting (module level, so that a worker process can run it)."""
    plan, served, contact, scene_config, record, engine = job
    sim = _simulator(engine, scene_config, contact)
    n = len(plan.q)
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

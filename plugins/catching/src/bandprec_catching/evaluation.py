"""Evaluation of a catching model on a set of throws (Sec. 5.5): test loss, limits, catch error, timing."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from bandprec import DynamicsLayer, Trajectory

from .loss import at_time

if TYPE_CHECKING:
    from .task import Catching

__all__ = ["catch_error", "evaluate", "refine"]


def catch_error(task: Catching, trajectory: Trajectory) -> torch.Tensor:
    """‖f(q(t_catch)) − p_catch‖ per throw, m."""
    qc, _ = at_time(trajectory.q, trajectory.q_start, trajectory.extras["t_catch"], task.dt)
    return (task.kinematics.position(qc, task.frame) - trajectory.extras["p_catch"]).norm(dim=-1)


#: Batches up to this size run on one thread: their ops are too small to split, and idle
#: OpenMP threads competing with other work on the machine cost milliseconds.
SMALL_BATCH = 32


@contextlib.contextmanager
def _threads_for(batch: int) -> Iterator[None]:
    threads = torch.get_num_threads()
    if batch <= SMALL_BATCH and threads > 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def refine(task: Catching, model: nn.Module, throws: torch.Tensor, iterations: int = 1) -> Trajectory:
    """The a-posteriori refinement of Sec. 5.5, iterated: ask the network again for p_catch + (p_catch − f(q(t_catch)))."""
    with _threads_for(len(throws)):
        traj = model(throws)
        aim = torch.zeros_like(throws[:, :3])
        for _ in range(iterations):
            qc, _ = at_time(traj.q, traj.q_start, traj.extras["t_catch"], task.dt)
            aim = aim + traj.extras["p_catch"] - task.kinematics.position(qc, task.frame)
            traj = model(throws, aim=aim, timing=traj.extras)
    return traj


@torch.no_grad()
def evaluate(
    task: Catching, model: nn.Module, throws: torch.Tensor, *, chunk: int = 1000, refinements: int = 3,
    collision_every: int = 5,
) -> dict[str, float]:
    """The figures of Sec. 5.5 on ``throws`` (e.g. the test grid).

    Collisions are checked at every ``collision_every``-th knot and the last (0: not checked).
    """
    from .collisions import CollisionChecker

    model.eval()
    checker = CollisionChecker(task.scene) if collision_every else None
    collisions = []
    layer = DynamicsLayer(task.robot, dt=task.dt)
    weights = task.test_weights()
    loss, torque_ok, velocity_ok, errors = [], [], [], {k: [] for k in range(refinements + 1)}
    ok = []
    for x in torch.split(throws, chunk):
        traj = model(x)
        ok.append(traj.extras["ok"].numpy())
        _, dyn = layer(traj.q, traj.q_start)
        terms = {**dyn, **task.loss_terms(x, traj, traj.q)}
        loss.append(sum(weights[k] * v for k, v in terms.items()).numpy())
        tr, vr = task.limit_ratios(traj)
        torque_ok.append(tr <= 1.0)
        velocity_ok.append(vr <= 1.0)
        errors[0].append(catch_error(task, traj).numpy())
        if checker is not None:
            qn = traj.q.numpy()
            first = checker.first_collisions(qn, every=collision_every)
            mount = [any("mount" in pair for pair in checker.colliding_pairs(qn[i, k])) for i, k in enumerate(first) if k >= 0]
            collisions.append((int((first >= 0).sum()), int(sum(mount))))
        for k in range(1, refinements + 1):
            errors[k].append(catch_error(task, refine(task, model, x, k)).numpy())
    loss, torque_ok, velocity_ok = np.concatenate(loss), np.concatenate(torque_ok), np.concatenate(velocity_ok)
    err = {k: np.concatenate(v) * 1e3 for k, v in errors.items()}
    metrics = {
        "throws": float(len(throws)),
        "test_loss_mean": float(loss.mean()),
        "torque_limit_exceeded": float((~torque_ok).sum()),
        "velocity_limit_exceeded": float((~velocity_ok).sum()),
        "catch_error_mean_mm": float(err[0].mean()),
        "catch_error_p95_mm": float(np.percentile(err[0], 95)),
    }
    if checker is not None:
        metrics["collisions"] = float(sum(c[0] for c in collisions))
        metrics["collisions_with_mount"] = float(sum(c[1] for c in collisions))
        metrics["collision_check_every_knots"] = float(collision_every)
    for k in range(1, refinements + 1):
        metrics[f"catch_error_refined{k}_mean_mm"] = float(err[k].mean())
        metrics[f"catch_error_refined{k}_p95_mm"] = float(np.percentile(err[k], 95))
    metrics.update(_timing(task, model, throws[:256]))
    return metrics


def _timing(task: Catching, model: nn.Module, throws: torch.Tensor, repeats: int = 20) -> dict[str, float]:
    """Inference time with one refinement: one ball at a time (median) and a batch of 256 (per ball)."""
    single = []
    for i in range(repeats):
        t0 = time.perf_counter()
        refine(task, model, throws[i : i + 1], 1)
        single.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    refine(task, model, throws, 1)
    batched = (time.perf_counter() - t0) / len(throws)
    return {"inference_single_ms": 1e3 * float(np.median(single)), "inference_batched_ms_per_ball": 1e3 * batched}

"""Evaluation of a catching model on a set of throws (Sec. 5.5): test loss, limits, catch error, collisions, timing."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
import torch
from torch import nn

from bandprec import DynamicsLayer, Trajectory
from bandprec_catching.collisions import CollisionChecker
from bandprec_catching.geometry import CatchGeometry, HasGeometry, geometry_of
from bandprec_catching.interpolation import at_time
from bandprec_catching.plan.refinement import kinematic_correction, network_passes, refine

__all__ = ["EvaluatedTask", "catch_error", "evaluate", "median_ms"]

#: The plans that get every figure: the network's own, the paper's refinement (one pass) and ours.
FULL = ("raw", "network", "kinematic")


class EvaluatedTask(HasGeometry, Protocol):
    """What :func:`evaluate` needs of a task (a :class:`~bandprec_catching.Catching`): its geometry and test loss."""

    def loss_terms(self, inputs: torch.Tensor, trajectory: Trajectory, q_out: torch.Tensor) -> dict[str, torch.Tensor]: ...

    def test_weights(self) -> dict[str, float]: ...

    def limit_ratios(self, trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray]: ...


def catch_error(geometry: CatchGeometry | HasGeometry, trajectory: Trajectory) -> torch.Tensor:
    """‖f(q(t_catch)) − p_catch‖ per throw, m; ``geometry``: the task's (or the task)."""
    geo = geometry_of(geometry)
    qc, _ = at_time(trajectory.q, trajectory.q_start, trajectory.extras["t_catch"], geo.dt)
    return (geo.kinematics.position(qc, geo.frame) - trajectory.extras["p_catch"]).norm(dim=-1)


def _figures(
    task: EvaluatedTask, geo: CatchGeometry, layer: DynamicsLayer, throws: torch.Tensor, traj: Trajectory,
    checker: CollisionChecker | None, every: int,
) -> dict[str, np.ndarray]:
    """Per throw: the test loss, the peak torque and velocity ratios, the catch error (m) and collisions."""
    _, dyn = layer(traj.q, traj.q_start)
    terms = {**dyn, **task.loss_terms(throws, traj, traj.q)}
    weights = task.test_weights()
    torque, velocity = task.limit_ratios(traj)
    out = {
        "loss": sum(weights[k] * v for k, v in terms.items()).numpy(), "torque": torque, "velocity": velocity,
        "error": catch_error(geo, traj).numpy(), **{f"term_{k}": (weights[k] * v).numpy() for k, v in terms.items()},
    }
    if checker is not None:
        qn = traj.q.numpy()
        first = checker.first_collisions(qn, every=every)
        out["collision"] = first >= 0
        out["mount"] = np.array(
            [k >= 0 and any("mount" in pair for pair in checker.colliding_pairs(qn[i, k])) for i, k in enumerate(first)]
        )
    return out


@torch.no_grad()
def evaluate(
    task: EvaluatedTask, model: nn.Module, throws: torch.Tensor, *, chunk: int = 1000, refinements: int = 3,
    collision_every: int = 5, brief: bool = False,
) -> dict[str, float]:
    """The figures of Sec. 5.5 on ``throws`` (e.g. the test grid), for the network's own plans,
    after the paper's refinement (1..``refinements`` passes) and after ours (``kinematic_``).

    Collisions are checked at every ``collision_every``-th knot and the last (0: not checked), for the
    network's plans and ours. ``brief``: for comparing models, only the catch error after either
    refinement (the paper's: one pass), and no timing.
    """
    model.eval()
    geo = task.geometry
    checker = CollisionChecker(geo.scene) if collision_every else None
    layer = DynamicsLayer(geo.robot, dt=geo.dt)
    parts: dict[str, list[dict[str, np.ndarray]]] = {name: [] for name in FULL}
    passes: dict[int, list[np.ndarray]] = {} if brief else {k: [] for k in range(2, refinements + 1)}
    for x in torch.split(throws, chunk):
        raw = model(x)
        refined = list(network_passes(geo, model, x, max(1, len(passes) + 1), raw))  # the paper's, pass by pass
        network, kinematic = refined[0], kinematic_correction(geo, raw)
        parts["raw"].append(_figures(task, geo, layer, x, raw, checker, collision_every))
        if brief:
            parts["network"].append({"error": catch_error(geo, network).numpy()})
            parts["kinematic"].append({"error": catch_error(geo, kinematic).numpy()})
            continue
        parts["kinematic"].append(_figures(task, geo, layer, x, kinematic, checker, collision_every))
        parts["network"].append(_figures(task, geo, layer, x, network, None, collision_every))  # no collision check (time)
        for k in passes:
            passes[k].append(catch_error(geo, refined[k - 1]).numpy())
    metrics = {"throws": float(len(throws))}
    for name in FULL:
        fig = {key: np.concatenate([p[key] for p in parts[name]]) for key in parts[name][0]}
        prefix = "" if name == "raw" else f"{name}_"
        err = fig["error"] * 1e3
        metrics.update({
            f"{prefix}catch_error_mean_mm": float(err.mean()),
            f"{prefix}catch_error_p95_mm": float(np.percentile(err, 95)),
            f"{prefix}catch_error_max_mm": float(err.max()),
        })
        if "loss" in fig:
            metrics.update({
                f"{prefix}test_loss_mean": float(fig["loss"].mean()),
                f"{prefix}torque_limit_exceeded": float((fig["torque"] > 1.0).sum()),
                f"{prefix}velocity_limit_exceeded": float((fig["velocity"] > 1.0).sum()),
            })
        if "collision" in fig:
            metrics[f"{prefix}collisions"] = float(fig["collision"].sum())
            metrics[f"{prefix}collisions_with_mount"] = float(fig["mount"].sum())
        if name == "raw":  # the test loss term by term (weighted)
            metrics.update({k: float(v.mean()) for k, v in fig.items() if k.startswith("term_")})
    for k, errors in passes.items():
        err = np.concatenate(errors) * 1e3
        metrics[f"network{k}_catch_error_mean_mm"] = float(err.mean())
        metrics[f"network{k}_catch_error_p95_mm"] = float(np.percentile(err, 95))
    if checker is not None:
        metrics["collision_check_every_knots"] = float(collision_every)
    metrics.update({f"start_q{j}": float(v) for j, v in enumerate(model.q0.detach())})
    if not brief:
        metrics.update(_timing(geo, model, throws[:256]))
    return metrics


def median_ms(fn: Callable[[int], object], repeats: int) -> float:
    """The median wall time of ``fn(i)`` for i = 0..repeats − 1, ms (after one warm-up call)."""
    fn(0)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def _timing(geo: CatchGeometry, model: nn.Module, throws: torch.Tensor, repeats: int = 50) -> dict[str, float]:
    """Inference time including the refinement: one ball at a time (median of ``repeats``) and a batch
    of 256 (per ball), for our refinement (``kinematic``) and the paper's (``network``, one pass)."""
    out, n = {}, len(throws)
    for method in ("kinematic", "network"):
        out[f"{method}_inference_single_ms"] = median_ms(
            lambda i, m=method: refine(geo, model, throws[i % n : i % n + 1], m), repeats
        )
        t0 = time.perf_counter()
        refine(geo, model, throws, method)
        out[f"{method}_inference_batched_ms_per_ball"] = 1e3 * (time.perf_counter() - t0) / n
    return out

"""``bandprec catch``: plan one catch with a trained model and print a summary (a plugin subcommand)."""

from __future__ import annotations

import argparse

import numpy as np

__all__ = ["add"]


def add(subparsers: argparse._SubParsersAction) -> None:
    """Add ``catch`` to the ``bandprec`` command (entry point of the group ``bandprec.commands``)."""
    p = subparsers.add_parser(
        "catch", help="plan a catch for one throw", description="Plan a catch with a trained model and print a summary."
    )
    p.add_argument("--position", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"), help="ball position at t = 0 (m)")
    p.add_argument("--velocity", type=float, nargs=3, required=True, metavar=("VX", "VY", "VZ"), help="ball velocity at t = 0 (m/s)")
    p.add_argument("--model", help="model file or run directory (default: the shipped model)")
    p.add_argument("--no-refine", action="store_true", help="skip the a-posteriori refinement (Sec. 5.5)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import torch

    import bandprec

    from .evaluation import catch_error
    from .planner import Catcher

    catcher = Catcher.load(args.model)
    plan = catcher.plan(np.array([args.position]), np.array([args.velocity]), refine=not args.no_refine)
    if not plan.ok[0]:
        print("this throw cannot be served: the ball never crosses z = 0 or lies far outside the trained range")
        return 1
    traj = bandprec.Trajectory(
        torch.from_numpy(plan.q), torch.from_numpy(plan.q_start[None]),
        {"t_catch": torch.from_numpy(plan.t_catch), "p_catch": torch.from_numpy(plan.p_catch)},
    )
    error = float(catch_error(catcher.task, traj)[0]) * 1e3
    torque, velocity = bandprec.metrics.limit_ratios(catcher.task.robot, plan.dt, traj.q, traj.q_start)
    print(f"catch at t = {plan.t_catch[0]:.3f} s, ball at {np.round(plan.p_catch[0], 3).tolist()} m "
          f"moving {np.round(plan.v_catch[0], 2).tolist()} m/s")
    print(f"bat–ball distance at the catch: {error:.1f} mm")
    print(f"peak torque {100 * torque[0]:.0f} % and peak velocity {100 * velocity[0]:.0f} % of the limits")
    print(f"trajectory: {plan.q.shape[1]} knots at {1 / plan.dt:.0f} Hz from start {np.round(plan.q_start, 3).tolist()} rad")
    return 0

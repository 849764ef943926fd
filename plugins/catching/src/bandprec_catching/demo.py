"""``python -m bandprec_catching.demo``: plan catches for sample throws with the shipped model, print the numbers.

The throws are drawn from the training distribution (Sec. 5.4) with a fixed seed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import bandprec
from bandprec_catching.ball import sample_throws
from bandprec_catching.evaluation import catch_error
from bandprec_catching.plan.planner import Catcher


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--throws", type=int, default=1000)
    parser.add_argument("--model", help="model file or run directory (default: the shipped model)")
    parser.add_argument(
        "--simulate", type=int, default=200, help="physics-check this many of the plans (our refinement) (0: none)"
    )
    args = parser.parse_args(argv)
    catcher = Catcher.load(args.model)
    throws = sample_throws(args.throws, torch.Generator().manual_seed(7)).numpy()
    print(f"{args.throws} throws from the training distribution, shipped model ({catcher.task.knots} knots)")
    print(f"{'catch error (mm)':34s} {'mean':>7s} {'p95':>7s} {'max':>7s}   over τ*  over q̇*")
    labels = {"none": "no refinement", "network": "the paper's refinement (network)", "kinematic": "our refinement (kinematic)"}
    for method, label in labels.items():
        t0 = time.perf_counter()
        plan = catcher.plan(throws[:, :3], throws[:, 3:], refine=method)
        elapsed = time.perf_counter() - t0
        traj = plan.trajectory()
        err = catch_error(catcher.task.geometry, traj).numpy()[plan.served] * 1e3
        torque, velocity = bandprec.tasks.metrics.limit_ratios(catcher.task.robot, plan.dt, traj.q, traj.q_start)
        print(f"{label:34s} {err.mean():7.2f} {np.percentile(err, 95):7.2f} {err.max():7.2f}"
              f"   {int((torque > 1).sum()):7d}  {int((velocity > 1).sum()):7d}")
    print("(over τ*, over q̇*: plans that exceed a joint's torque or velocity limit anywhere)")
    print(f"served throws: {int(plan.served.sum())} of {len(plan.ok)} (the ball comes down through the catch height, from "
          "within the training distribution)")
    print(f"peak torque {100 * torque.max():.0f} %, peak velocity {100 * velocity.max():.0f} % of the limits")
    single = []
    for i in range(min(100, len(throws))):
        t1 = time.perf_counter()
        catcher.plan(throws[i : i + 1, :3], throws[i : i + 1, 3:])
        single.append(time.perf_counter() - t1)
    print(f"planning with our refinement: {1e3 * float(np.median(single)):.2f} ms for one ball (median of "
          f"{len(single)}), {1e3 * elapsed / len(throws):.3f} ms per ball in one batch of {len(throws)}")
    if args.simulate > 0:
        from bandprec_catching.physics.simulation import ContactConfig, simulate, subset, usable_cores

        n = min(args.simulate, len(throws))
        contact = ContactConfig()
        result = simulate(subset(plan, np.arange(n)), contact, workers=min(2, usable_cores()))
        print(f"MuJoCo contact check of the first {n} plans (restitution {contact.restitution}): "
              f"caught {100 * result.success_rate:.1f} %, " + ", ".join(f"{k} {v}" for k, v in result.counts().items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

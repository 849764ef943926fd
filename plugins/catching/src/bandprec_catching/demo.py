"""``python -m bandprec_catching.demo``: plan catches for sample throws with the shipped model, print the figures.

The throws are drawn from the training distribution (Sec. 5.4) with a fixed seed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import bandprec

from .ball import sample_throws
from .evaluation import catch_error
from .planner import Catcher


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--throws", type=int, default=1000)
    parser.add_argument("--model", help="model file or run directory (default: the shipped model)")
    parser.add_argument("--simulate", type=int, default=200, help="physics-check this many of the refined plans (0: none)")
    args = parser.parse_args(argv)
    catcher = Catcher.load(args.model)
    throws = sample_throws(args.throws, torch.Generator().manual_seed(7)).numpy()
    print(f"{args.throws} throws from the training distribution, shipped model ({catcher.task.knots} knots)")
    print(f"{'':28s} {'mean':>9s} {'p95':>9s} {'max':>9s}")
    for refine in (False, True):
        t0 = time.perf_counter()
        plan = catcher.plan(throws[:, :3], throws[:, 3:], refine=refine)
        elapsed = time.perf_counter() - t0
        traj = plan.trajectory()
        err = catch_error(catcher.task, traj).numpy()[plan.ok] * 1e3
        label = "catch error, refined (mm)" if refine else "catch error (mm)"
        print(f"{label:28s} {err.mean():9.2f} {np.percentile(err, 95):9.2f} {err.max():9.2f}")
        torque, velocity = bandprec.metrics.limit_ratios(catcher.task.robot, plan.dt, traj.q, traj.q_start)
    print(f"served throws: {int(plan.ok.sum())} of {len(plan.ok)}")
    print(f"trajectories over a torque limit: {int((torque > 1).sum())}, over a velocity limit: {int((velocity > 1).sum())}")
    print(f"peak torque {100 * torque.max():.0f} %, peak velocity {100 * velocity.max():.0f} % of the limits")
    print(f"planning with refinement: {1e3 * elapsed / len(throws):.3f} ms per ball in one batch of {len(throws)}")
    if args.simulate > 0:
        import os

        from .simulation import ContactConfig, subset, simulate

        n = min(args.simulate, len(throws))
        contact = ContactConfig()
        result = simulate(subset(plan, np.arange(n)), contact, workers=min(2, os.cpu_count() or 1))
        print(f"MuJoCo contact check of the first {n} refined plans (restitution {contact.restitution}): "
              f"caught {100 * result.success_rate:.1f} %, " + ", ".join(f"{k} {v}" for k, v in result.counts().items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

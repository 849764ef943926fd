"""Per-instance solve time: ``bandprec.solve`` on the reach problem of benchmarks/crocoddyl_reach.py.

    .venv/bin/python benchmarks/solve_speed.py [--knots 225] [--alpha 1000] [--repeats 5]
    make bench-crocoddyl        # this script and crocoddyl's FDDP on the same problem, one after the other

The UR10 (the paper's limits and motor inertia) starts at rest at a pose in front of it,
T knots of Δt = 0.008 s, and its tool must reach a target at the middle knot: the paper's
dynamic loss (eqs. 7, 9, 10; weights 1, 1, 5) plus α ‖p_tool − p*‖² as a ``FramePosition``
term, so that H is the Gauss–Newton matrix of the whole loss. Timed: the median wall time
of whole solves from rest to a relative decrease below 10⁻⁹, on this process's threads.
"""

from __future__ import annotations

import argparse
import math
import statistics

import numpy as np
import torch

import bandprec

START = (0.0, -1.2, 1.6, -1.97, -1.57, 0.0)
OFFSET = (0.6, 0.3, -0.4, 0.2, 0.3, 0.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--knots", type=int, default=225)
    parser.add_argument("--alpha", type=float, default=1e3)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    robot = bandprec.model.robots.ur10()
    kin = bandprec.Kinematics(robot)
    q0 = torch.tensor(START, dtype=torch.float64)
    target = kin.position(q0 + torch.tensor(OFFSET, dtype=torch.float64), "tool0")[None].numpy()
    mid = args.knots // 2
    terms = bandprec.default_residuals() + [
        bandprec.FramePosition("tool0", name="target", time="t", target="p", scale=math.sqrt(2.0))
    ]
    kwargs = dict(dt=0.008, residuals=terms, constraints=(), weights={"target": args.alpha},
                  data={"t": np.array([mid * 0.008]), "p": target}, tolerance=1e-9)
    initial = np.repeat(np.array(START)[None, None], args.knots, axis=1)
    times, solution = [], None
    for _ in range(args.repeats + 1):  # the first is a warm-up
        solution = bandprec.solve(robot, initial, np.array(START)[None], **kwargs)
        times.append(solution.seconds)
    times = times[1:]
    q_mid = torch.from_numpy(solution.q[0, mid - 1])
    error = float((kin.position(q_mid, "tool0") - torch.from_numpy(target[0])).norm()) * 1e3
    print(f"bandprec.solve, T = {args.knots}, α = {args.alpha:g}: median {statistics.median(times) * 1e3:.0f} ms over "
          f"{args.repeats} solves ({min(times) * 1e3:.0f}–{max(times) * 1e3:.0f}), {int(solution.iterations[0])} "
          f"accepted steps, loss {solution.loss[0]:.5g}, tool error at the middle knot {error:.3g} mm, "
          f"converged {bool(solution.converged[0])}")


if __name__ == "__main__":
    main()

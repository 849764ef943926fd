"""Limits as penalties or as constraints in bandprec.solve: a Kinova via-point task with active velocity limits.

The user's task of issue 23: the Kinova Jaco2 (q̇* 36–48 °/s) starts at rest, its tool passes a via point p1
at mid-time and stops at a goal p2 at T = 150 knots (1.2 s); p1, p2 within ±15 cm (±10 cm in z) of the
start's tool position, 8 instances (seed 0). Three ways to state the limits, each from the start at rest:

* none: effort + task only (the optimum's joint velocity shows how hard the limits are pulled);
* penalty: the paper's soft limits (eqs. 9, 10; ``residuals=default_residuals()``, ``constraints=()``);
* constraints: effort + task, the robot's limits as constraints (the default of ``bandprec.solve``).

Prints per method: instances converged, accepted steps, via and goal errors (mm), the largest ratio to each
limit, the largest excess over a limit. Run: ``python benchmarks/limits_solve.py [--iterations 200]``.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch

import bandprec

FRAME = "j2s6s200_end_effector"
START = np.array([0.0, 2.9, 1.3, 4.2, 1.4, 0.0])
KNOTS, DT, BATCH, WEIGHT = 150, 0.008, 8, 1e4


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=200)
    args = parser.parse_args()
    robot = bandprec.model.robots.kinova()
    kin = bandprec.Kinematics(robot)
    home = kin.position(torch.tensor(START), FRAME).numpy()
    rng = np.random.default_rng(0)
    span = np.array([0.15, 0.15, 0.1])
    p1, p2 = (home + rng.uniform(-span, span, (BATCH, 3)) for _ in range(2))
    data = {"t1": np.full(BATCH, KNOTS * DT / 2), "p1": p1, "t2": np.full(BATCH, KNOTS * DT), "p2": p2}
    task = [bandprec.FramePosition(FRAME, name="via", time="t1", target="p1"),
            bandprec.FramePosition(FRAME, name="goal", time="t2", target="p2")]
    methods = {
        "none": dict(residuals=[bandprec.TorqueEffort(), *task], constraints=()),
        "penalty": dict(residuals=[*bandprec.default_residuals(), *task], constraints=()),
        "constraints": dict(residuals=[bandprec.TorqueEffort(), *task]),
    }
    print(f"Kinova via point, T = {KNOTS}, {BATCH} instances, max_iterations = {args.iterations}")
    print(f"{'method':12} {'conv':>5} {'steps':>9} {'via mm':>13} {'goal mm':>13} {'τ ratio':>8} {'q̇ ratio':>8} "
          f"{'q ratio':>8} {'excess':>8} {'s':>6}")
    for name, kwargs in methods.items():
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", bandprec.ConvergenceWarning)
            sol = bandprec.solve(robot, np.tile(START, (BATCH, KNOTS, 1)), np.tile(START, (BATCH, 1)), dt=DT, data=data,
                                 weights={"via": WEIGHT, "goal": WEIGHT}, max_iterations=args.iterations, **kwargs)
        q = torch.from_numpy(sol.q)
        via = np.linalg.norm(kin.position(q[:, KNOTS // 2 - 1], FRAME).numpy() - p1, axis=1) * 1e3
        goal = np.linalg.norm(kin.position(q[:, -1], FRAME).numpy() - p2, axis=1) * 1e3
        r = sol.limit_ratios
        print(f"{name:12} {int(sol.converged.sum()):>3}/{BATCH} {int(np.median(sol.iterations)):>5} med "
              f"{np.median(via):6.2f} {via.max():6.1f} {np.median(goal):6.2f} {goal.max():6.1f} "
              f"{r['torque'].max():8.3f} {r['velocity'].max():8.3f} {r['position'].max():8.3f} "
              f"{max(0.0, max(v.max() for v in r.values()) - 1):8.4f} {time.perf_counter() - t0:6.1f}")
    print("via/goal mm: median and largest; ratios and excess: the largest over the instances")


if __name__ == "__main__":
    main()

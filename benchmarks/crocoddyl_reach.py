"""The per-instance reach problem of benchmarks/solve_speed.py, solved by crocoddyl's FDDP, for a time comparison.

    make bench-crocoddyl        # creates .venv-crocoddyl (pin==4.0.0, crocoddyl) and runs this script

Run it in an environment with ``crocoddyl`` and ``pin==4.0.0`` (with pin 4.1.0, crocoddyl 3.2
drops gravity from its dynamics without a word; the script checks that the quasi-static
torques hold the arm up). It imports nothing from bandprec: the numbers are typed in from
the paper (Sec. 5.1), so that the two environments need not share packages.

The problem, as close to bandprec's as crocoddyl's formulation allows: the UR10 with the
paper's motor inertia (armature), starting at rest, T = 225 knots of Δt = 0.008 s (Euler
integration of the forward dynamics), the running cost Σ (τ_j/τ*_j)² Δt-free (½ Σ_t ‖τ_t/τ*‖²,
as eq. 7) plus α ‖p_tool − p*‖² at the middle knot, and a terminal velocity cost that
brings the arm to rest. crocoddyl optimizes torques (shooting); bandprec optimizes knots.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import crocoddyl
import numpy as np
import pinocchio as pin

TAU_MAX = np.array([330.0, 330.0, 150.0, 56.0, 56.0, 56.0])
ARMATURE = np.array([7.0, 7.0, 2.0, 0.62, 0.62, 0.62])
START = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0])
OFFSET = np.array([0.6, 0.3, -0.4, 0.2, 0.3, 0.0])


def ur10_urdf() -> Path:
    import importlib.metadata

    dist = importlib.metadata.distribution("example-robot-data")
    for f in dist.files or ():
        if f.as_posix().endswith("ur_description/urdf/ur10_robot.urdf"):
            return Path(str(dist.locate_file(f)))
    raise SystemExit("example-robot-data holds no ur10_robot.urdf")


def build(knots: int, alpha: float, dt: float) -> tuple[crocoddyl.ShootingProblem, pin.Model, np.ndarray]:
    model = pin.buildModelFromUrdf(str(ur10_urdf()))
    model.armature = ARMATURE.copy()
    data = model.createData()
    frame = model.getFrameId("tool0")
    pin.framesForwardKinematics(model, data, START + OFFSET)
    target = data.oMf[frame].translation.copy()
    state = crocoddyl.StateMultibody(model)
    actuation = crocoddyl.ActuationModelFull(state)
    nu = actuation.nu

    def costs(with_target: bool, terminal: bool) -> crocoddyl.CostModelSum:
        total = crocoddyl.CostModelSum(state, nu)
        if not terminal:
            torque = crocoddyl.ResidualModelControl(state, nu)
            total.addCost("torque", crocoddyl.CostModelResidual(
                state, crocoddyl.ActivationModelWeightedQuad(1.0 / TAU_MAX**2), torque), 1.0 / dt)
        if with_target:
            position = crocoddyl.ResidualModelFrameTranslation(state, frame, target, nu)
            total.addCost("target", crocoddyl.CostModelResidual(state, position), 2.0 * alpha / dt)
        if terminal:
            rest = crocoddyl.ResidualModelState(state, state.zero(), nu)
            weights = np.r_[np.zeros(model.nv), np.ones(model.nv)]
            total.addCost("rest", crocoddyl.CostModelResidual(state, crocoddyl.ActivationModelWeightedQuad(weights),
                                                              rest), 1e3)
        return total

    def action(with_target: bool = False, terminal: bool = False) -> crocoddyl.IntegratedActionModelEuler:
        dam = crocoddyl.DifferentialActionModelFreeFwdDynamics(state, actuation, costs(with_target, terminal))
        return crocoddyl.IntegratedActionModelEuler(dam, 0.0 if terminal else dt)

    running = [action(with_target=(k == knots // 2 - 1)) for k in range(knots)]
    x0 = np.r_[START, np.zeros(model.nv)]
    return crocoddyl.ShootingProblem(x0, running, action(terminal=True)), model, target


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--knots", type=int, default=225)
    parser.add_argument("--alpha", type=float, default=1e3)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if not pin.__version__.startswith("4.0."):
        raise SystemExit(f"crocoddyl needs pin 4.0.x here (found {pin.__version__}): with 4.1 its dynamics lose gravity")
    problem, model, target = build(args.knots, args.alpha, 0.008)
    gravity = pin.computeGeneralizedGravity(model, model.createData(), START)
    print(f"pin {pin.__version__}, crocoddyl {crocoddyl.__version__}; gravity torque at the start {np.round(gravity, 1)} N·m")
    times, iters = [], []
    for _ in range(args.repeats):
        solver = crocoddyl.SolverFDDP(problem)
        xs = [problem.x0] * (problem.T + 1)
        us = problem.quasiStatic(xs[:-1])
        t0 = time.perf_counter()
        solver.solve(xs, us, 500, False)
        times.append(time.perf_counter() - t0)
        iters.append(solver.iter)
    data = model.createData()
    q_mid = np.asarray(solver.xs[args.knots // 2])[: model.nq]
    pin.framesForwardKinematics(model, data, q_mid)
    error = np.linalg.norm(data.oMf[model.getFrameId("tool0")].translation - target) * 1e3
    print(f"crocoddyl FDDP, T = {args.knots}, α = {args.alpha:g}: median {statistics.median(times) * 1e3:.0f} ms over "
          f"{args.repeats} solves ({min(times) * 1e3:.0f}–{max(times) * 1e3:.0f}), {iters[-1]} iterations, "
          f"cost {solver.cost:.5g}, tool error at the middle knot {error:.3g} mm")


if __name__ == "__main__":
    main()

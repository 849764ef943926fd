"""The per-instance part of the benchmark across robots, tasks and methods (``make bench-suite``).

Cells: robots UR10, Panda, Kinova Jaco2 × tasks "reach" (the tool to a target at the last knot, from rest) and
"via point" (the via-point plugin's task: a via point at mid-time, then a goal), each on ``--instances`` inputs
drawn from the task's boxes (seed 0), T = 150. Every method starts from rest at the start pose and gets the same
``--iterations`` budget:

* ``solve``: ``bandprec.solve`` with its defaults (the effort and the task terms; the limits as constraints);
* ``solve-penalty``: ``bandprec.solve`` on the paper's penalized loss (eqs. 9, 10), no constraints;
* ``L-BFGS``: SciPy's L-BFGS-B (no bounds) per instance on the same penalized loss, its gradient from the layer;
* ``Adam``: plain Adam per instance on the penalized loss, no preconditioning (lr ``--adam-lr`` rad).

Reported per cell and method: instances converged (the solve's own verdict; "-" for methods without one), the
task error (mm: mean and largest), the objective f = effort + task terms relative to the best feasible one found
(a reference solve with 1000 iterations and tolerance 1e-12 among them; only plans that keep every limit to
1e-3 count, the others show "infeasible"), plans over a limit by more than 1e-3, and the seconds per instance.
Run: ``python benchmarks/suite.py [--instances 8] [--iterations 200]``.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import scipy.optimize
import torch
from bandprec_reaching import ARMS as REACH_ARMS
from bandprec_via_point import ViaPoint

import bandprec
from bandprec.layer.backward import Backward
from bandprec.solver import limit_ratios

DT, KNOTS, WEIGHT, FEASIBLE = 0.008, 150, 1e4, 1e-3


def reach_problem(robot_name: str, n: int, rng: np.random.Generator) -> dict:
    """The tool to a target drawn from the reaching box (the via-point goal box for the Kinova) at the last knot."""
    if robot_name in REACH_ARMS:
        arm = REACH_ARMS[robot_name]
        robot, frame, start, box = arm.robot(), arm.frame, np.array(arm.start), arm.box
    else:
        task = ViaPoint(robot=robot_name)
        robot, frame, start, box = task.robot, task.frame_name, task.start.numpy(), task.arm.goal_box
    low, high = np.array(box).T
    target = low + rng.uniform(size=(n, 3)) * (high - low)
    terms = [bandprec.FramePosition(frame, name="goal", time="t", target="p", scale=np.sqrt(2.0))]
    data = {"t": np.full(n, KNOTS * DT), "p": target}
    return {"robot": robot, "start": start, "terms": terms, "weights": {"goal": WEIGHT}, "data": data,
            "errors": lambda q: frame_errors(robot, q, start, [(frame, "t", "p")], data)}


def via_problem(robot_name: str, n: int, rng: np.random.Generator) -> dict:
    """The via-point plugin's task on ``n`` inputs drawn by its sampler."""
    task = ViaPoint(robot=robot_name, knots=KNOTS)
    inputs = task.sample(n, torch.Generator().manual_seed(int(rng.integers(2**31))))
    problem = task.instance_problem(inputs)
    tasks = [t for t in problem.residuals if isinstance(t, bandprec.FramePosition)]
    extra = [t for t in problem.residuals if isinstance(t, bandprec.TerminalBraking)]
    weights = {t.name: problem.weights[t.name] for t in tasks + extra}
    start = task.start.numpy()
    pairs = [(t.frame, t.time, t.target) for t in tasks]
    return {"robot": task.robot, "start": start, "terms": extra + tasks, "weights": weights, "data": dict(problem.data),
            "errors": lambda q: frame_errors(task.robot, q, start, pairs, problem.data)}


def frame_errors(robot, q, start, pairs, data) -> np.ndarray:
    """The largest distance (mm) over the task's frame terms, per instance: the frame at q(t) against its target."""
    kin = bandprec.Kinematics(robot)
    full = np.concatenate([np.broadcast_to(start, (len(q), 1, robot.dof)), q, q[:, -1:]], axis=1)
    worst = np.zeros(len(q))
    for frame, time_key, target_key in pairs:
        s = np.clip(data[time_key] / DT, 0, KNOTS)
        k = np.minimum(np.floor(s).astype(int), KNOTS)
        rows = np.arange(len(q))
        qt = full[rows, k] + (s - k)[:, None] * (full[rows, k + 1] - full[rows, k])
        p = kin.position(torch.from_numpy(qt), frame).numpy()
        worst = np.maximum(worst, np.linalg.norm(p - data[target_key], axis=1) * 1e3)
    return worst


def penalized(problem: dict) -> tuple[Backward, np.ndarray]:
    """The penalized loss's residual terms (the paper's three, the task's) and their weights."""
    terms = [*bandprec.default_residuals(), *problem["terms"]]
    w = {**bandprec.tasks.PAPER_DYNAMICS_WEIGHTS, **problem["weights"]}
    spec = Backward(problem["robot"], DT, terms, 0.0, "none", True, None, None)
    return spec, np.array([[w[t.name] for t in terms]])


def value_and_gradient(spec: Backward, w: np.ndarray, q: np.ndarray, start: np.ndarray, data: dict) -> tuple[float, np.ndarray]:
    ctx = spec.context(q[None], np.broadcast_to(start, (1, 2, len(start))).copy(), data)
    res = spec.residuals(ctx)
    grad = spec.assemble(ctx, res, w)[0]
    return float(spec.own_loss(res, w)[0]), grad.reshape(-1)


def objective(problem: dict, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """f = effort + task terms per instance, and the largest excess over a limit."""
    terms = [bandprec.TorqueEffort(), *problem["terms"]]
    w = np.array([[1.0, *(problem["weights"][t.name] for t in problem["terms"])]] * len(q))
    spec = Backward(problem["robot"], DT, terms, 0.0, "none", True, None, None)
    ctx = spec.context(q, np.broadcast_to(problem["start"], (len(q), 2, len(problem["start"]))).copy(), problem["data"])
    excess = np.max([r for r in limit_ratios(ctx).values()], axis=0) - 1.0
    return spec.own_loss(spec.residuals(ctx), w), np.maximum(excess, 0.0)


def run_solve(problem: dict, iterations: int, penalty: bool, tolerance: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    n = len(problem["data"]["t" if "t" in problem["data"] else "t_goal"])
    init = np.tile(problem["start"], (n, KNOTS, 1))
    kwargs = dict(residuals=[*bandprec.default_residuals(), *problem["terms"]], constraints=()) if penalty else dict(
        residuals=[bandprec.TorqueEffort(), *problem["terms"]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", bandprec.ConvergenceWarning)
        sol = bandprec.solve(problem["robot"], init, np.tile(problem["start"], (n, 1)), dt=DT, weights=problem["weights"],
                             data=problem["data"], max_iterations=iterations, tolerance=tolerance, **kwargs)
    return sol.q, sol.converged


def run_per_instance(problem: dict, iterations: int, method: str, adam_lr: float) -> np.ndarray:
    spec, w = penalized(problem)
    start, dof = problem["start"], len(problem["start"])
    n = len(next(iter(problem["data"].values())))
    out = []
    for b in range(n):
        data = {k: v[b : b + 1] for k, v in problem["data"].items()}
        x0 = np.tile(start, KNOTS)
        if method == "L-BFGS":
            def fun(x: np.ndarray, data: dict = data) -> tuple[float, np.ndarray]:
                return value_and_gradient(spec, w, x.reshape(KNOTS, dof), start, data)

            x = scipy.optimize.minimize(fun, x0, jac=True, method="L-BFGS-B", options={"maxiter": iterations}).x
        else:
            x, m, v = x0.copy(), np.zeros_like(x0), np.zeros_like(x0)
            for i in range(1, iterations + 1):
                g = value_and_gradient(spec, w, x.reshape(KNOTS, dof), start, data)[1]
                m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
                x = x - adam_lr * (m / (1 - 0.9**i)) / (np.sqrt(v / (1 - 0.999**i)) + 1e-12)
        out.append(x.reshape(KNOTS, dof))
    return np.stack(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--instances", type=int, default=8)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--adam-lr", type=float, default=1e-3)
    args = parser.parse_args()
    print(f"per-instance: {args.instances} instances a cell, T = {KNOTS}, {args.iterations} iterations a method")
    print(f"{'robot':7} {'task':9} {'method':14} {'conv':>5} {'err mean':>9} {'err max':>9} {'f / best':>10} "
          f"{'over':>5} {'s/inst':>7}")
    for robot_name in ("ur10", "panda", "kinova"):
        for task_name, make in (("reach", reach_problem), ("via point", via_problem)):
            problem = make(robot_name, args.instances, np.random.default_rng(0))
            reference = run_solve(problem, 1000, penalty=False, tolerance=1e-12)[0]
            plans = {}
            for method in ("solve", "solve-penalty", "L-BFGS", "Adam"):
                t0 = time.perf_counter()
                if method.startswith("solve"):
                    q, conv = run_solve(problem, args.iterations, penalty=method == "solve-penalty")
                    verdict = f"{int(conv.sum())}/{len(conv)}"
                else:
                    q, verdict = run_per_instance(problem, args.iterations, method, args.adam_lr), "-"
                plans[method] = (q, verdict, (time.perf_counter() - t0) / args.instances)
            f_ref, x_ref = objective(problem, reference)
            candidates = [f_ref] + [np.where(objective(problem, q)[1] <= FEASIBLE, objective(problem, q)[0], np.inf)
                                    for q, _, _ in plans.values()]
            best = np.min(np.where(x_ref <= FEASIBLE, candidates[0], np.inf)[None].tolist() + candidates[1:], axis=0)
            for method, (q, verdict, seconds) in plans.items():
                f, excess = objective(problem, q)
                err = problem["errors"](q)
                feasible = excess <= FEASIBLE
                ratio = f"{np.max(f[feasible] / best[feasible]):10.4f}" if feasible.all() else f"{'infeasible':>10}"
                print(f"{robot_name:7} {task_name:9} {method:14} {verdict:>5} {err.mean():9.2f} {err.max():9.2f} {ratio} "
                      f"{int((~feasible).sum()):>5} {seconds:7.2f}", flush=True)
    print("f / best: the largest over the instances of f relative to the best feasible f found for that instance")


if __name__ == "__main__":
    bandprec.keep_freed_memory()
    main()

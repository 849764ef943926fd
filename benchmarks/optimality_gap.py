r"""How far a catching network's plans are from the per-instance optimum of the same loss.

    .venv/bin/python benchmarks/optimality_gap.py [RUN_DIR] [--states 200] [--out docs/results.md]

RUN_DIR: a catching run directory or planner file (default: the shipped model). The states
are every k-th of the 50 000-state test grid (10·10·5·10·5·2, Sec. 5.5), k = 50 000/states.
For each, the network's plan (its catch time and its learned start kept) is the initial
guess of ``bandprec.solve``, which minimizes the same test loss (the dynamics terms with
the paper's weights and c = 0.9, eq. 24 with α_ṗ = α_b = 10, the shoulder-lift and mount
terms) over the knots q_1..q_T: H of the dynamics with the curvature of eqs. 16–18
(``task_curvature``), the rest of the task's curvature learned from secant pairs, the
balance term's gradient taken through the reaction force too (the same value). Reported:
the mean loss of the plans and of the optima, the relative gap, the catch error of both,
and the solve's time and iterations.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from bandprec_catching import evaluation
from bandprec_catching.plan.planner import Catcher

import bandprec

sys.path.insert(0, str(Path(__file__).parent))
from _sections import publish  # noqa: E402

GRID = (10, 10, 5, 10, 5, 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", nargs="?", help="run directory or planner file (default: the shipped model)")
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--out", help="write the section optimality-gap into this Markdown page")
    args = parser.parse_args()
    catcher = Catcher.load(args.model)
    task, model = catcher.task, catcher.model
    task.options["test_grid"] = list(GRID)
    grid = task.test_inputs()
    throws = grid[:: max(1, len(grid) // args.states)][: args.states]
    with torch.no_grad():
        plan = model(throws)
    weights = task.test_weights()
    terms = bandprec.default_residuals() + task.task_residuals()  # the dynamics, and eqs. 16–18's curvature
    names = [t.name for t in terms]
    extras = {k: v.detach() for k, v in plan.extras.items()}
    trajectory = bandprec.Trajectory(plan.q.detach(), plan.q_start.detach(), extras)

    def task_loss(q: torch.Tensor) -> torch.Tensor:
        parts = task.task_terms(trajectory, q, exact=True)
        return sum(weights[k] * v for k, v in parts.items())

    t0 = time.perf_counter()
    solution = bandprec.solve(
        task.robot, plan.q.detach().numpy(), plan.q_start.detach().numpy(), dt=task.dt, task_loss=task_loss,
        residuals=terms, constraints=(), weights={k: weights[k] for k in names}, data={k: v.numpy() for k, v in extras.items()},
        max_iterations=args.iterations, tolerance=1e-9,
    )
    seconds = time.perf_counter() - t0
    net_loss, opt_loss = solution.initial_loss, solution.loss
    gap = (net_loss - opt_loss) / opt_loss
    optimum = bandprec.Trajectory(torch.from_numpy(solution.q), plan.q_start.detach(), extras)
    err_net = evaluation.catch_error(task.geometry, trajectory).numpy() * 1e3
    err_opt = evaluation.catch_error(task.geometry, optimum).numpy() * 1e3
    tq_net, v_net = task.limit_ratios(trajectory)
    tq_opt, v_opt = task.limit_ratios(optimum)
    label = args.model or "the shipped model"
    lines = [
        "## Optimality gap: the network's plans against per-instance optima",
        "",
        "Regenerate with",
        "",
        "    .venv/bin/python benchmarks/optimality_gap.py" + (f" {args.model}" if args.model else "")
        + f" --states {args.states}" + (f" --out {args.out}" if args.out else ""),
        "",
        f"Model: {label}. {len(throws)} states of the 50 000-state test grid (every "
        f"{len(grid) // len(throws)}th). Each network plan (its catch time and learned start kept) is the initial "
        "guess of `bandprec.solve`, which minimizes the same test loss over q_1..q_T (the balance term's gradient "
        "through the reaction force too). "
        f"{int(solution.converged.sum())} of {len(throws)} solves converged (relative decrease below 10⁻⁹) within "
        f"{args.iterations} iterations; median {int(np.median(solution.iterations))} accepted steps. The whole batch took "
        f"{seconds:.0f} s on {platform.machine()}.",
        "",
        "| | network's plan | per-instance optimum |",
        "|---|---|---|",
        f"| mean test loss | {net_loss.mean():.4g} | {opt_loss.mean():.4g} |",
        f"| median relative gap (f_net − f*)/f* | {np.median(gap):.3g} | |",
        f"| mean relative gap | {gap.mean():.3g} | |",
        f"| largest relative gap | {gap.max():.3g} | |",
        f"| catch-position error, mean (mm) | {err_net.mean():.3g} | {err_opt.mean():.3g} |",
        f"| trajectories over a torque limit | {int((tq_net > 1).sum())} | {int((tq_opt > 1).sum())} |",
        f"| trajectories over a velocity limit | {int((v_net > 1).sum())} | {int((v_opt > 1).sum())} |",
    ]
    publish(lines, args.out, "optimality-gap")


if __name__ == "__main__":
    main()

r"""Can a different loss make the catch robust? Per-instance optima of modified catching losses, over the contact cells.

    .venv/bin/python benchmarks/robust_plans.py [--throws 12] [--horizontal 0.7] [--vertical 0.4] \\
        [--rebound-weight 0] [--rebound-restitution 0.4] [--iterations 150]

Random throws (seed 1). The shipped network's plan of each is the initial guess of ``bandprec.solve``,
which minimizes the test loss (docs/results.md, "Optimality gap") with two changes: the bat's velocity
target at the catch is (c_h v_x, c_h v_y, c_v v_z) of the ball's velocity v instead of c_v v (eq. 17),
and the bat axis is set against the ball's velocity relative to that target, so the impact stays along
the axis (eq. 18); with ``--rebound-weight`` w > 0 the post-impact terms of ``loss.rebound`` are added
(w · rebound_position + 0.033 w · rebound_rotation, the eqs. 16/18 weight ratio). The optima, unrefined
(refined our way with ``--refine``), are simulated in MuJoCo in the envelope's 18 contact cells (cone × restitution × friction). Printed: the
relative impact speed, the bat's speed and tilt at the catch, the limits, and the rate per cell.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from bandprec_catching import loss
from bandprec_catching.ball import sample_throws
from bandprec_catching.interpolation import at_time
from bandprec_catching.physics import envelope as env
from bandprec_catching.plan.planner import Catcher
from bandprec_catching.plan.refinement import kinematic_correction

import bandprec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--throws", type=int, default=12)
    parser.add_argument("--horizontal", type=float, default=0.7, help="c_h")
    parser.add_argument("--vertical", type=float, default=0.4, help="c_v")
    parser.add_argument("--rebound-weight", type=float, default=0.0)
    parser.add_argument("--rebound-restitution", type=float, default=0.4)
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--refine", action="store_true", help="our kinematic refinement of the optima before simulating")
    args = parser.parse_args()
    catcher = Catcher.load()
    task, model = catcher.task, catcher.model
    throws = sample_throws(args.throws, torch.Generator().manual_seed(1))
    with torch.no_grad():
        out = model(throws)
    weights = task.test_weights()
    terms = bandprec.default_residuals() + [t for t in task.task_residuals() if t.name == "position_curvature"]
    extras = {k: v.detach() for k, v in out.extras.items()}
    trajectory = bandprec.Trajectory(out.q.detach(), out.q_start.detach(), extras)
    start = out.q_start.detach()
    factor = torch.tensor([args.horizontal, args.horizontal, args.vertical], dtype=torch.float64)
    kin, frame, dt = task.kinematics, task.frame, task.dt

    def task_loss(q: torch.Tensor) -> torch.Tensor:
        parts = task.task_terms(trajectory, q, exact=True)
        qc, qdc = at_time(q, start, extras["t_catch"], dt)
        _, rotation = kin.placement(qc, frame)
        velocity, _ = kin.velocity(qc, qdc, frame)
        v = extras["v_catch"]
        parts["velocity"] = (velocity - factor * v).square().sum(-1)
        parts["rotation"] = torch.linalg.cross(rotation[..., 2], -(v - factor * v)).square().sum(-1)
        total = sum(weights[k] * value for k, value in parts.items())
        if args.rebound_weight > 0:
            r = loss.rebound(kin, frame, q, start, extras, dt, args.rebound_restitution)
            total = total + args.rebound_weight * (r["rebound_position"] + 0.033 * r["rebound_rotation"])
        return total

    t0 = time.perf_counter()
    solution = bandprec.solve(
        task.robot, out.q.detach().numpy(), start.numpy(), dt=dt, task_loss=task_loss, residuals=terms, constraints=(),
        weights={t.name: weights[t.name] for t in terms}, data={k: v.numpy() for k, v in extras.items()},
        max_iterations=args.iterations, tolerance=1e-9,
    )
    q = torch.from_numpy(solution.q)
    if args.refine:
        q = kinematic_correction(task.geometry, bandprec.Trajectory(q, start, extras)).q
    qc, qdc = at_time(q, start, extras["t_catch"], dt)
    velocity, _ = kin.velocity(qc, qdc, frame)
    position, rotation = kin.placement(qc, frame)
    relative = (extras["v_catch"] - velocity).norm(dim=-1)
    tilt = torch.rad2deg(torch.acos(rotation[..., 2, 2].clamp(-1, 1)))
    torque, speed = task.limit_ratios(bandprec.Trajectory(q, start, extras))
    error = (position - extras["p_catch"]).norm(dim=-1) * 1e3
    print(f"c_h {args.horizontal}, c_v {args.vertical}, rebound weight {args.rebound_weight}, "
          f"{'refined' if args.refine else 'unrefined'}: solved in "
          f"{time.perf_counter() - t0:.0f} s; at the catch: relative speed {relative.mean():.2f} m/s, bat speed "
          f"{velocity.norm(dim=-1).mean():.2f} m/s, tilt {tilt.mean():.1f}°, catch error {error.mean():.1f} mm; "
          f"peak torque {torque.max():.2f}, peak velocity {speed.max():.2f} of the limits")
    p = throws.numpy()
    plan = dataclasses.replace(catcher.plan(p[:, :3], p[:, 3:]), q=q.numpy())
    cells = [c for c in env.default_envelope() if c.r_ball is None and not c.bat_delay]
    result = env.simulate_envelope(plan, cells, workers=args.workers)
    for cell, r in zip(cells, result.results):
        print(f"  {cell.label}: {100 * r.success_rate:.0f} %")
    worst, rate = result.worst
    print(f"worst cell {worst.label}: {100 * rate:.0f} %; best {100 * result.rates.max():.0f} %")


if __name__ == "__main__":
    main()

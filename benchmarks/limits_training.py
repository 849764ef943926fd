"""Training with the limits as the paper's penalties or as constraints: the via-point task on the Kinova Jaco2.

For each seed and each ``limits`` setting (``penalty``: eqs. 9, 10 at 90 %; ``constraints``: the robot's torque,
velocity and position limits at ``constraint_fraction`` with shared multipliers), trains ``via_point`` with
``robot: kinova`` for ``--steps`` steps (the task's other defaults), then evaluates the task's test grid (216
plans): via and goal errors, and how many plans break a torque, velocity or joint-position limit. Run:
``python benchmarks/limits_training.py [--steps 400] [--seeds 0 1 2] [--out DIR]``; about 2 min a run on 2 cores.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import bandprec
from bandprec.training import train as tr


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--robot", default="kinova")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="limits_training_"))
    keys = ("via_error_mean_mm", "goal_error_mean_mm", "torque_limit_exceeded", "velocity_limit_exceeded",
            "position_limit_exceeded", "max_velocity_ratio")
    print(f"via_point on the {args.robot}, {args.steps} steps, seeds {args.seeds}; runs in {out}")
    results: dict[str, list[dict[str, float]]] = {}
    for limits in ("penalty", "constraints"):
        for seed in args.seeds:
            t0 = time.perf_counter()
            config = tr.resolve_config({"task": "via_point", "task_options": {"robot": args.robot}, "steps": args.steps,
                                        "seed": seed, "limits": limits, "workers": 0})
            run = tr.train(config, out / f"{limits}-{seed}", progress=False)
            metrics = run.task.evaluate(run.model, run.task.test_inputs())
            results.setdefault(limits, []).append(metrics)
            shown = " ".join(f"{k}={metrics[k]:.4g}" for k in keys if k in metrics)
            print(f"{limits:12} seed {seed}: {shown} ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"\n{'limits':12} " + " ".join(f"{k:>26}" for k in keys))
    for limits, rows in results.items():
        cells = []
        for k in keys:
            values = [r[k] for r in rows if k in r]
            sd = statistics.stdev(values) if len(values) > 1 else 0.0
            cells.append(f"{statistics.mean(values):>17.4g} ± {sd:<6.2g}" if values else f"{'-':>26}")
        print(f"{limits:12} " + " ".join(cells))
    print(f"mean ± sd over {len(args.seeds)} seeds; test plans: {int(results['penalty'][0].get('test_inputs', 0))}")


if __name__ == "__main__":
    bandprec.keep_freed_memory()
    main()

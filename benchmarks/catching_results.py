"""Regenerate docs/results.md: a catching model's figures on the 6-D test grid, beside the paper's.

    .venv/bin/python benchmarks/catching_results.py RUN_DIR [--grid 10 10 5 10 5 2] [--out docs/results.md]

RUN_DIR is a run directory of ``bandprec train catching`` (or a planner file). The grid
has the given number of points per axis over the target box (x, y, z, vx, vy, vz; Sec.
5.4), traced back 1 s; 10·10·5·10·5·2 = 50 000 states by default.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from bandprec_catching import Catching  # noqa: E402
from bandprec_catching.planner import Catcher  # noqa: E402

PAPER = {
    "test_loss_mean": "10.92",
    "torque_limit_exceeded": "0",
    "velocity_limit_exceeded": "0",
    "catch_error_mean_mm": "17.3",
    "catch_error_refined1_mean_mm": "10.5",
    "inference_single_ms": "≈ 2 (TensorFlow, notebook CPU, with refinement)",
    "collisions": "not reported",
}
LABELS = {
    "throws": "test states",
    "test_loss_mean": "mean test loss (α_ṗ = α_b = 10)",
    "torque_limit_exceeded": "trajectories over a torque limit",
    "velocity_limit_exceeded": "trajectories over a velocity limit",
    "catch_error_mean_mm": "catch-position error, mean (mm)",
    "catch_error_p95_mm": "catch-position error, 95th percentile (mm)",
    "catch_error_refined1_mean_mm": "… after one refinement, mean (mm)",
    "catch_error_refined1_p95_mm": "… after one refinement, p95 (mm)",
    "catch_error_refined2_mean_mm": "… after two refinements, mean (mm)",
    "catch_error_refined2_p95_mm": "… after two refinements, p95 (mm)",
    "catch_error_refined3_mean_mm": "… after three refinements, mean (mm)",
    "catch_error_refined3_p95_mm": "… after three refinements, p95 (mm)",
    "collisions": "trajectories with a self- or mount collision",
    "collisions_with_mount": "… of which the first colliding knot touches the mount",
    "collision_check_every_knots": "collision check: every n-th knot (and the last)",
    "inference_single_ms": "inference per ball incl. one refinement, single ball (ms)",
    "inference_batched_ms_per_ball": "inference per ball incl. one refinement, batch of 256 (ms)",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir")
    parser.add_argument("--grid", type=int, nargs=6, default=[10, 10, 5, 10, 5, 2])
    parser.add_argument("--out", default="docs/results.md")
    args = parser.parse_args()
    catcher = Catcher.load(args.run_dir)
    task = Catching(**{**catcher.task.options, "test_grid": args.grid})
    throws = task.test_inputs()
    t0 = time.perf_counter()
    metrics = task.evaluate(catcher.model, throws)
    elapsed = time.perf_counter() - t0
    config_path = Path(args.run_dir) / "config.json"
    config = json.loads(config_path.read_text()) if config_path.is_file() else {}
    rows = "\n".join(
        f"| {LABELS.get(k, k)} | {v:.6g} | {PAPER.get(k, '')} |" for k, v in metrics.items()
    )
    text = f"""# Catching: results on the test grid

Regenerate with

    .venv/bin/python benchmarks/catching_results.py {args.run_dir} --grid {' '.join(map(str, args.grid))}

Model: `{args.run_dir}` (training config: `{json.dumps({k: config[k] for k in ('steps', 'lr', 'damping', 'optimizer') if k in config})}`).
Test set: a regular grid of {' × '.join(map(str, args.grid))} = {len(throws)} target states over
[0.8, 1.2] × [0, 0.6] × [−0.1, 0.2] m × [−3.7, −2.7] × [−0.5, 0.5] × [−4.1, −3.9] m/s, traced
back 1 s (Sec. 5.4). Evaluation took {elapsed:.0f} s on {platform.machine()} ({os.cpu_count()} cores).

| figure | this model | paper (Sec. 5.5) |
|---|---|---|
{rows}

The refinement is the paper's a-posteriori step (ask the network for 2p_catch − f(q(t_catch)))
applied once, and iterated (each further step adds the remaining error again). Collisions
are checked on the URDF's collision meshes plus a mount column (Pinocchio + coal, pairs
on adjacent joints left out) at every {int(metrics.get('collision_check_every_knots', 0))}th knot and the last.

## Where the set-up differs from the paper's

* **Recipe.** The paper's (Sec. 5.4: 8000 steps, SGD 5·10⁻⁴ decaying × 0.9 every 100
  steps, no damping) diverges here within 3 steps. With damping λ = 3 it trains, but the
  learning rate has decayed to 6·10⁻⁵ by step 2000 while the position loss still stalls
  near 0.014 m² (≈ 12 cm), so the blending of α_ṗ, α_b never starts
  (`configs/catching_paper.json`). The default recipe (`bandprec train catching`) keeps
  λ = 3 and decays × 0.9 every 1000 steps over 12 000 steps.
* **c_v = 0.3** (eq. 17; the paper gives no value). With c_v = 0.5 and 8000 steps the
  model reached a 40 mm mean catch error with 62 of 1000 random throws over a velocity
  limit (`python -m bandprec_catching.demo` on that run).
* **Scene.** Mount, bat offset, ball radius and mass are our choices (docs/catching.md);
  the paper's robot is a two-arm pi4 workerbot whose arm mounting is not given.
* **Timing.** The paper's ≈ 2 ms is TensorFlow on a notebook CPU; ours is PyTorch on one
  core of this machine, including one refinement (a second network pass).
* **Collisions.** The paper reports none; its robot's mounting is unknown. Here the arm
  is checked against a 0.25 × 0.25 m pedestal column under its base. The paper's
  self-collision term (a limit on the shoulder-lift angle only) does not keep the
  forearm off it: a model trained without our extra `mount_clearance` term (forearm and
  wrist frames kept out of a 0.3 m cylinder around the pedestal below base height + 0.1 m,
  weight 300) collided in 29 858 of these 50 000 trajectories, all with the pedestal.
* **Velocity limit.** About 2 % of the grid's trajectories exceed a velocity limit (by
  up to ≈ 10 %): the grid's corners are the hardest throws, and the soft limit term
  (α_q̇* = 5, penalty from 90 %) trades them against the catch. Open.
* **Ablations** (t_catch = t_base; start configuration fixed) need two more full training
  runs each and have not been run yet: train them with
  `bandprec train catching --config` and `task_options` `{{"fixed_catch_time": true}}` or
  `{{"learn_start": false}}`, then rerun this script on their run directories.
"""
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    main()

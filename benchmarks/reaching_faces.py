"""The reaching test-grid error split by how many faces of the target box a target lies on.

    .venv/bin/python benchmarks/reaching_faces.py RUN_DIR [RUN_DIR ...]

0 faces: interior; 1: a face; 2: an edge; 3: a corner (docs/benchmarks.md).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

import bandprec
from bandprec.training.rundir import load_run


def main() -> None:
    for run_dir in sys.argv[1:]:
        _config, task, model = load_run(run_dir)
        x = task.test_inputs()
        with torch.no_grad():
            traj = model(x)
            position, _ = task.kinematics.placement(traj.q[:, task.reach_knot - 1], task.frame)
        error = (position - x[:, :3]).norm(dim=-1).numpy() * 1e3
        torque, _ = bandprec.tasks.metrics.limit_ratios(task.robot, task.dt, traj.q, traj.q_start)
        box = x[:, :3].numpy()
        faces = (np.isclose(box, task.low.numpy()) | np.isclose(box, task.high.numpy())).sum(1)
        cells = [f"{k} faces: {error[faces == k].mean():.2f} mm (n = {(faces == k).sum()})" for k in range(4)]
        print(f"{run_dir}: " + ", ".join(cells) + f"; all {error.mean():.2f} mm; torque violations {(torque > 1).sum()}")


if __name__ == "__main__":
    main()

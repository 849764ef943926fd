r"""Gradient norms of a catching run's model at its checkpoint (the basis for ``clip_grad_norm``).

    .venv/bin/python benchmarks/gradient_norms.py RUN_DIR [RUN_DIR ...] [--batches 40]

Draws ``--batches`` training batches (seed 123) and prints percentiles of the norm of the
preconditioned gradient of all parameters, with the run's layer settings and the
blending state of its checkpoint. Nothing is updated.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from bandprec.training.rundir import RunDir, load_checkpoint, load_run
from bandprec.training.train import build_layer


def norms(run_dir: str, batches: int) -> tuple[float, np.ndarray]:
    config, task, model = load_run(run_dir)
    schedule = task.schedule()
    schedule.load_state_dict(load_checkpoint(RunDir(run_dir).checkpoint)["task"])
    config.workers = 0
    layer = build_layer(task, config)
    gen = torch.Generator().manual_seed(123)
    out = []
    for _ in range(batches):
        x = task.sample(config.batch_size, gen)
        traj = model(x)
        q, dyn = layer(traj.q, traj.q_start)
        terms = {**dyn, **task.loss_terms(x, traj, q)}
        weights = schedule.weights(1)
        model.zero_grad()
        sum(weights[k] * v.mean() for k, v in terms.items()).backward()
        out.append(float(torch.sqrt(sum((p.grad**2).sum() for p in model.parameters() if p.grad is not None))))
    return schedule.blend, np.array(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--batches", type=int, default=40)
    args = parser.parse_args()
    print("| run | α blend | p10 | median | p90 | max |\n|---|---|---|---|---|---|")
    for run in args.runs:
        blend, n = norms(run, args.batches)
        p = np.percentile(n, [10, 50, 90, 100])
        print(f"| `{run}` | {blend:.2f} | " + " | ".join(f"{v:.1f}" for v in p) + " |")


if __name__ == "__main__":
    main()

r"""The "timing" section of docs/results.md: planning time per ball, with each refinement.

    .venv/bin/python benchmarks/catching_timing.py [MODEL] [--repeats 1000] [--out docs/results.md]

Run it on an idle machine: one ball at a time (the median of ``--repeats`` planning calls,
``refine`` of ``bandprec_catching.plan.refinement`` and the whole ``Catcher.plan``) and batches
of 256 and 1000 throws (per ball), for our refinement, the paper's and none.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import torch
from bandprec_catching import Catcher, refine, sample_throws
from bandprec_catching.evaluation import median_ms

sys.path.insert(0, str(Path(__file__).parent))
from _sections import write_section  # noqa: E402 (benchmarks/ on the path first)

NAMES = {"kinematic": "ours (kinematic)", "network": "the paper's (network, one pass)", "none": "none"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", nargs="?", help="model file or run directory (default: the shipped model)")
    parser.add_argument("--repeats", type=int, default=1000)
    parser.add_argument("--out", default="docs/results.md")
    args = parser.parse_args()
    catcher = Catcher.load(args.model)
    geometry, model = catcher.task.geometry, catcher.model
    throws = sample_throws(1000, torch.Generator().manual_seed(3))
    p0, v0 = throws[:, :3].numpy(), throws[:, 3:].numpy()
    n = len(throws)
    rows = []
    for method, name in NAMES.items():
        one = median_ms(lambda i, m=method: refine(geometry, model, throws[i % n : i % n + 1], m), args.repeats)
        plan = median_ms(
            lambda i, m=method: catcher.plan(p0[i % n : i % n + 1], v0[i % n : i % n + 1], refine=m), args.repeats
        )
        batches = []
        for size in (256, 1000):
            t0 = time.perf_counter()
            catcher.plan(p0[:size], v0[:size], refine=method)
            batches.append(1e3 * (time.perf_counter() - t0) / size)
        rows.append(f"| {name} | {one:.3f} | {plan:.3f} | {batches[0]:.4f} | {batches[1]:.4f} |")
    command = "    .venv/bin/python benchmarks/catching_timing.py" + (f" {args.model}" if args.model else "")
    text = f"""## Planning time

Regenerate (on an idle machine) with

{command}

Milliseconds per ball on {platform.machine()} ({os.cpu_count()} cores; single balls run on one
thread): one ball at a time, the median of {args.repeats} calls of `refine` (the networks in torch and the
refinement) and of the whole `Catcher.plan` (with the input checks; with our refinement or none it runs
the networks in NumPy, `bandprec_catching.plan.inference`),
and batches of 256 and 1000 throws through `Catcher.plan`. The model: {args.model or "the shipped one"}.
The paper: ≈ 2 ms per ball with its refinement (TensorFlow, a notebook CPU).

| refinement | one ball, `refine` | one ball, `Catcher.plan` | batch of 256 | batch of 1000 |
|---|---|---|---|---|
{chr(10).join(rows)}
"""
    write_section(args.out, "timing", text, title="# Catching: results")
    print(text)


if __name__ == "__main__":
    main()

r"""Training speed: one process (``--workers 0``, the default where the compiled kernels run, and ``--workers 1``,
the default on the Python path) against two ranks
(``--nproc 2`` and ``torchrun --nproc-per-node 2``), same config and seed, side by side.

    .venv/bin/python benchmarks/distributed_speed.py [--task catching] [--steps 150] [--repeats 3]

Each repeat runs every mode once (the order rotated, so that a slow moment of the machine does not favour one
mode) as its own ``bandprec train`` command into a fresh run directory. It prints, per mode, the medians of the
command's wall time (start-up included) and of the training loop's steps per second (from ``log.csv``'s ``time``
column, the first ``--warmup`` steps left out), then the ratios the targets of docs/training.md name:
``--nproc 2`` wall time over one process's (target ≤ 0.75), ``--nproc 2`` steps/s over ``--workers 1``'s (catching:
target ≥ 1.7), and the largest relative difference of the last log row between the modes (target ≤ 1e-6).
Run it on a quiet machine: other jobs on the same cores falsify every ratio.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODES = {
    "workers=0": ["-m", "bandprec", "train", "{task}", "--workers", "0"],
    "workers=1": ["-m", "bandprec", "train", "{task}", "--workers", "1"],
    "--nproc 2": ["-m", "bandprec", "train", "{task}", "--nproc", "2", "--workers", "0"],
    "torchrun 2": ["-m", "torch.distributed.run", "--nproc-per-node", "2", "-m", "bandprec", "train", "{task}",
                   "--workers", "0"],
}


def run(mode: str, task: str, steps: int, out: Path) -> float:
    """One ``bandprec train`` command of ``mode``; its wall time in seconds."""
    args = [a.format(task=task) for a in MODES[mode]] + ["--steps", str(steps), "--out", str(out), "--quiet"]
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        sys.exit(f"{mode} failed (exit code {done.returncode}):\n{done.stderr[-2000:]}")
    return wall


def rows(out: Path) -> list[dict[str, float]]:
    with open(out / "log.csv", newline="") as fh:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="catching")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=10, help="first steps left out of the steps per second")
    parser.add_argument("--modes", default=",".join(MODES), help=f"comma-separated, of: {', '.join(MODES)}")
    args = parser.parse_args()
    modes = [m.strip() for m in args.modes.split(",")]
    unknown = sorted(set(modes) - set(MODES))
    if unknown or args.steps <= args.warmup + 1:
        sys.exit(f"unknown modes {unknown}" if unknown else "--steps must exceed --warmup + 1")
    walls: dict[str, list[float]] = {m: [] for m in modes}
    rates: dict[str, list[float]] = {m: [] for m in modes}
    last: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix="bandprec-speed-") as tmp:
        for r in range(args.repeats):
            for i in range(len(modes)):
                mode = modes[(i + r) % len(modes)]
                out = Path(tmp) / f"{r}_{i}"
                walls[mode].append(run(mode, args.task, args.steps, out))
                log = rows(out)
                t0, t1 = log[args.warmup - 1]["time"], log[-1]["time"]
                rates[mode].append((len(log) - args.warmup) / (t1 - t0))
                last[mode] = {k: v for k, v in log[-1].items() if k != "time"}
                print(f"repeat {r + 1}/{args.repeats} {mode:11s} wall {walls[mode][-1]:7.2f} s  "
                      f"{rates[mode][-1]:6.2f} steps/s", flush=True)
    med_wall = {m: statistics.median(v) for m, v in walls.items()}
    med_rate = {m: statistics.median(v) for m, v in rates.items()}
    print(f"\n{args.task}, {args.steps} steps, {args.repeats} repeats: medians")
    print("| mode | wall (s) | steps/s (loop) |\n|---|---|---|")
    for m in modes:
        print(f"| {m} | {med_wall[m]:.2f} | {med_rate[m]:.2f} |")
    print()

    def ratio(label: str, a: str, b: str, table: dict[str, float], target: str) -> None:
        if a in table and b in table:
            print(f"{label}: {table[a] / table[b]:.3f} (target {target})")

    ratio("wall time, --nproc 2 / workers=0", "--nproc 2", "workers=0", med_wall, "≤ 0.75")
    ratio("wall time, --nproc 2 / workers=1", "--nproc 2", "workers=1", med_wall, "≤ 0.75")
    ratio("steps/s, --nproc 2 / workers=1 (the Python path's default)", "--nproc 2", "workers=1", med_rate, "≥ 1.7 for catching")
    ratio("steps/s, --nproc 2 / workers=0 (the default with the compiled kernels)", "--nproc 2", "workers=0", med_rate, "—")
    ref = last.get("workers=0") or next(iter(last.values()))
    for m, row in last.items():
        rel = max(abs(row[k] - ref[k]) / max(abs(ref[k]), 1e-300) for k in ref)
        print(f"last log row, {m} vs workers=0: largest relative difference {rel:.2e} (target ≤ 1e-6)")


if __name__ == "__main__":
    main()

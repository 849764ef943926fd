"""What the preconditioner is worth: the same task and loss, trained with and without H⁻¹.

    .venv/bin/python benchmarks/preconditioning.py [--task reaching] [--steps 800] [--out runs/preconditioning]

Trains the task's default recipe (preconditioned, plain SGD), the same with the exact
start-knot gradient (``start_gradient="exact"``), then the plain gradient
(``precondition=False``: the same loss, no H⁻¹) with SGD and with Adam over a sweep of
learning rates, and reports the final losses and test metrics of each. Writes the plot
``docs/img/preconditioning.png`` (loss against steps) and a Markdown table to stdout.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from bandprec.training import train as trainer  # noqa: E402
from bandprec.training.config import resolve_config  # noqa: E402
from bandprec.training.rundir import RunDir  # noqa: E402
from bandprec.training.train import train  # noqa: E402

BLOWUP_FACTOR = trainer.BLOWUP_FACTOR


def read_log(run_dir: Path) -> dict[str, list[float]]:
    with open(RunDir(run_dir).log, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k: [float(r[k]) for r in rows] for k in rows[0]} if rows else {}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="reaching")
    parser.add_argument("--steps", type=int, default=800)
    parser.add_argument("--out", default="runs/preconditioning")
    parser.add_argument("--plot", default="docs/img/preconditioning.png")
    parser.add_argument("--replot", action="store_true", help="only redraw the plot from the runs in --out")
    args = parser.parse_args()
    out = Path(args.out)
    cases = {
        "preconditioned, SGD (default recipe)": {},
        "preconditioned, SGD, exact start gradient": {"start_gradient": "exact"},
    }
    for lr in (1e-8, 1e-7):
        cases[f"plain gradient, SGD lr={lr:g}"] = {"precondition": False, "lr": lr, "damping": 0.0}
    for lr in (1e-3, 1e-2):
        cases[f"plain gradient, Adam lr={lr:g}"] = {
            "precondition": False, "optimizer": "Adam", "lr": lr, "damping": 0.0,
        }
    results = {}
    for name, overrides in cases.items():
        run_dir = out / name.replace(" ", "_").replace(",", "").replace("(", "").replace(")", "").replace("=", "")
        if args.replot:
            results[name] = {"log": read_log(run_dir), "metrics": {}, "status": "replot"}
            continue
        shutil.rmtree(run_dir, ignore_errors=True)
        config = resolve_config({"task": args.task, "steps": args.steps, "checkpoint_every": args.steps, **overrides})
        # the plain-gradient runs spike by far more than the trainer's blow-up stop allows (BLOWUP_FACTOR) and
        # partly recover: they run to the end with the stop off, so that their final losses can be compared
        trainer.BLOWUP_FACTOR = math.inf if overrides.get("precondition") is False else BLOWUP_FACTOR
        try:
            result = train(config, run_dir, progress=False, tensorboard=False)
            metrics = result.task.evaluate(result.model, result.task.test_inputs())
            status = "ok"
        except FloatingPointError as exc:
            metrics, status = {}, f"diverged ({str(exc).split(';')[0]})"
        results[name] = {"log": read_log(run_dir), "metrics": metrics, "status": status, "config": config.to_dict()}
        print(f"{name}: {status} {json.dumps({k: round(v, 3) for k, v in metrics.items()})}", flush=True)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name, res in results.items():
        log = res["log"]
        if not log:
            continue
        style = "-" if name.startswith("preconditioned") else "--"
        diverged = not all(math.isfinite(v) for v in log["total"]) or len(log["total"]) < args.steps
        label = name + (" (diverged)" if diverged else "")
        for ax, key in zip(axes, ("total", "position")):
            ax.plot(log["step"], log[key], style, label=label, lw=1.2)
    for ax, key in zip(axes, ("total loss", "position loss (m²)")):
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_ylabel(key)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylim(top=1e8)  # a diverging run would squash the rest
    axes[1].set_ylim(top=1.0)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{args.task}: preconditioned vs plain gradient (same loss), {args.steps} steps")
    fig.tight_layout()
    Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.plot, dpi=110)
    if args.replot:
        return

    print("\n| run | final total loss | peak total loss | final position loss | test position error mean (mm) | limit violations |")
    print("|---|---|---|---|---|---|")
    for name, res in results.items():
        log, m = res["log"], res["metrics"]
        if res["status"] != "ok":
            print(f"| {name} | {res['status']} | | | | |")
            continue
        tail = lambda key, log=log: sum(log[key][-50:]) / len(log[key][-50:])  # noqa: E731
        viol = int(m.get("torque_limit_exceeded", math.nan) + m.get("velocity_limit_exceeded", math.nan))
        peak = max(log["total"])
        print(f"| {name} | {tail('total'):.4g} | {peak:.3g} | {tail('position'):.3g} | {m['position_error_mean_mm']:.1f} | {viol} |")


if __name__ == "__main__":
    main()

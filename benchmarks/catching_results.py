r"""The "grid" section of docs/results.md: a catching model's figures on the 6-D test grid, beside the paper's.

    .venv/bin/python benchmarks/catching_results.py RUN_DIR [--grid 10 10 5 10 5 2] \
        [--compare LABEL=PATH ...] [--out docs/results.md]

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

import sys  # noqa: E402

from bandprec_catching import Catching, evaluation  # noqa: E402
from bandprec_catching.plan.planner import Catcher  # noqa: E402
from bandprec_catching.task import START  # noqa: E402

from bandprec.training.rundir import RunDir  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _sections import write_section  # noqa: E402

#: Rows of the main table: a figure for the network's plan, after the paper's refinement, after ours.
FIGURES = {
    "test_loss_mean": "mean test loss (α_ṗ = α_b = 10)",
    "torque_limit_exceeded": "trajectories over a torque limit",
    "velocity_limit_exceeded": "trajectories over a velocity limit",
    "catch_error_mean_mm": "catch-position error, mean (mm)",
    "catch_error_p95_mm": "catch-position error, 95th percentile (mm)",
    "catch_error_max_mm": "catch-position error, max (mm)",
    "collisions": "trajectories with a self- or mount collision",
    "collisions_with_mount": "… of which the first colliding knot touches the mount",
}
#: The paper's figure for each row: (without refinement, with the paper's).
PAPER = {
    "test_loss_mean": ("10.92", ""),
    "torque_limit_exceeded": ("0", ""),
    "velocity_limit_exceeded": ("0", ""),
    "catch_error_mean_mm": ("17.3", "10.5"),
    "collisions": ("not reported", ""),
}
PLANS = (("", "network's plan"), ("network_", "the paper's refinement (1 pass)"), ("kinematic_", "our refinement (kinematic)"))


#: The paper's mean test loss of its ablations (Sec. 5.5), keyed by the task option that makes them.
PAPER_ABLATION_LOSS = {"fixed_catch_time": "11.17", "learn_start": "10.96"}
COMPARED = (
    ("test_loss_mean", "mean test loss"), ("torque_limit_exceeded", "over τ*"), ("velocity_limit_exceeded", "over q̇*"),
    ("catch_error_mean_mm", "catch error (mm)"), ("network_catch_error_mean_mm", "paper's refinement (mm)"),
    ("kinematic_catch_error_mean_mm", "our refinement (mm)"), ("kinematic_velocity_limit_exceeded", "over q̇*, ours refined"),
    ("collisions", "collisions"), ("kinematic_collisions", "collisions, ours refined"),
)


def evaluate(path: str, grid: list[int], brief: bool = False) -> tuple[dict[str, float], dict, float]:
    catcher = Catcher.load(path)
    task = Catching(**{**catcher.task.options, "test_grid": grid})
    t0 = time.perf_counter()
    metrics = evaluation.evaluate(task, catcher.model, task.test_inputs(), brief=brief)
    return metrics, dict(catcher.task.options), time.perf_counter() - t0


def paper_loss(options: dict, metrics: dict[str, float]) -> str:
    """The paper's test loss of the same set-up: its ablations (Sec. 5.5) or its model (a learned start).

    Whether the start was learned is read from the model's q_0 (a model file may predate the option)."""
    if options.get("fixed_catch_time"):
        return PAPER_ABLATION_LOSS["fixed_catch_time"]
    start = [metrics.get(f"start_q{j}") for j in range(len(START))]
    if all(s is not None and abs(s - x) < 1e-9 for s, x in zip(start, START)):
        return PAPER_ABLATION_LOSS["learn_start"]
    return PAPER["test_loss_mean"][0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir")
    parser.add_argument("--grid", type=int, nargs=6, default=[10, 10, 5, 10, 5, 2])
    parser.add_argument("--compare", action="append", default=[], metavar="LABEL=PATH",
                        help="another model (run directory or planner file) to evaluate on the same grid")
    parser.add_argument("--out", default="docs/results.md")
    args = parser.parse_args()
    compare = [c.rsplit("=", 1) for c in args.compare]
    if any(len(c) != 2 for c in compare):
        parser.error("--compare takes LABEL=PATH")
    metrics, options, elapsed = evaluate(args.run_dir, args.grid)
    throws = int(metrics["throws"])
    config_path = RunDir(args.run_dir).config
    config = json.loads(config_path.read_text()) if config_path.is_file() else {}
    rows = "\n".join(
        f"| {label} | " + " | ".join(f"{metrics[p + key]:.6g}" if p + key in metrics else "" for p, _ in PLANS)
        + " | " + (paper_loss(options, metrics) if key == "test_loss_mean" else " / ".join(x for x in PAPER.get(key, ("",)) if x))
        + " |"
        for key, label in FIGURES.items()
    )
    passes = [k for k in (2, 3) if f"network{k}_catch_error_mean_mm" in metrics]
    rows_passes = "\n".join(
        f"| {k} | {metrics[f'network{k}_catch_error_mean_mm']:.4g} | {metrics[f'network{k}_catch_error_p95_mm']:.4g} |"
        for k in passes
    )
    plan_names = " | ".join(name for _, name in PLANS)
    others = []
    for label, path in compare:
        m, o, t = evaluate(path, args.grid, brief=True)
        print(f"{label}: {m}", flush=True)
        others.append((label, path, m, o, t))
    table = [
        "| model | " + " | ".join(name for _, name in COMPARED) + " | paper's test loss |",
        "|---|" + "---|" * (len(COMPARED) + 1),
    ]
    for label, path, m, o in [("this model", args.run_dir, metrics, options)] + [x[:4] for x in others]:
        table.append(f"| {label} (`{path}`) | " + " | ".join(f"{m[k]:.4g}" if k in m else "" for k, _ in COMPARED)
                     + f" | {paper_loss(o, m)} |")
    term_keys = [k for k in metrics if k.startswith("term_")]
    terms_table = [
        "| model | " + " | ".join(k[5:].replace("_", " ") for k in term_keys) + " | start configuration q_0 (rad) |",
        "|---|" + "---|" * (len(term_keys) + 1),
    ]
    for label, _path, m, _o in [("this model", args.run_dir, metrics, options)] + [x[:4] for x in others]:
        start = ", ".join(f"{m[f'start_q{j}']:.3f}" for j in range(6) if f"start_q{j}" in m)
        terms_table.append(f"| {label} | " + " | ".join(f"{m.get(k, float('nan')):.3g}" for k in term_keys) + f" | {start} |")
    compare_cmd = "".join(f' --compare "{c}"' for c in args.compare)
    text = f"""## Figures on the test grid

Regenerate with

    .venv/bin/python benchmarks/catching_results.py {args.run_dir} --grid {' '.join(map(str, args.grid))}{compare_cmd}

Model: `{args.run_dir}` (training config: `{json.dumps({k: config[k] for k in ('steps', 'lr', 'lr_decay_every', 'trust_radius', 'damping', 'optimizer') if k in config})}`, task options `{json.dumps({k: options[k] for k in ('velocity_factor', 'sample_margin')})}`).
Test set: a regular grid of {' × '.join(map(str, args.grid))} = {throws} target states over
[0.8, 1.2] × [0, 0.6] × [−0.1, 0.2] m × [−3.7, −2.7] × [−0.5, 0.5] × [−4.1, −3.9] m/s, traced
back 1 s (Sec. 5.4). Evaluation took {elapsed:.0f} s for this model ({', '.join(f'{x[4]:.0f}' for x in others)} s for each compared one, in brief) on {platform.machine()} ({os.cpu_count()} cores).

| figure | {plan_names} | paper (Sec. 5.5): plain / refined |
|---|---|---|---|---|
{rows}

The paper's refinement (Sec. 5.5) asks the network again, for the catch position
2p_catch − f(q(t_catch)). Ours (`bandprec_catching.plan.refinement`, the planner's default) moves
the catch configuration by the smallest joint step that puts the ball centre f(q) exactly on
p_catch and keeps the bat axis, and ramps the step in from the start with a quintic (the
start stays at rest, the tail after the catch is shifted rigidly). Collisions are checked on
the URDF's collision meshes plus a mount column (Pinocchio + coal, pairs on adjacent joints
left out) at every {int(metrics.get('collision_check_every_knots', 0))}th knot and the last.

The paper's refinement iterated (each pass adds the remaining error again):

| passes | mean (mm) | p95 (mm) |
|---|---|---|
| 1 | {metrics['network_catch_error_mean_mm']:.4g} | {metrics['network_catch_error_p95_mm']:.4g} |
{rows_passes}

The planning time per ball is in the section "Planning time" below
(`benchmarks/catching_timing.py`, run on an idle machine).

### Recipes and ablations on the same grid

{chr(10).join(table)}

"Over τ*" and "over q̇*" count trajectories that exceed a limit anywhere (the network's plans
unless the column says otherwise); the refinements are one pass of the paper's and ours; the
paper reports no violations for its model and its ablations.

The mean test loss term by term (weighted as in the test loss; the network's plans), and each
model's start configuration (`START` = −0.234, −0.487, 1.623, 1.092, −1.425, 0):

{chr(10).join(terms_table)}
"""
    write_section(args.out, "grid", text, title="# Catching: results")
    print(text)


if __name__ == "__main__":
    main()

r"""Physics-checked catch success (MuJoCo) of catching models: the "simulation" section of docs/results.md.

    .venv/bin/python benchmarks/catching_simulation.py \\
        --model "LABEL=RUN_DIR_OR_MODEL_FILE" [--model ...] [--throws 1000] [--grid-states 1000] \\
        [--sweep-throws 500] [--sweep-models 2] [--workers 2] [--out docs/results.md]

For every model: the success rate over ``--throws`` random throws from the training
distribution (seed 0) and over ``--grid-states`` states of the 50 000-state test grid, each
without refinement, with the paper's and with ours (the planner's default; the sweeps use
ours), at the default contact (ContactConfig()).
For the first ``--sweep-models`` models: the rate against the restitution; for the first:
against friction and ball radius, and a plot of success against the catch-position error.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from bandprec_catching import Catching, SceneConfig, sample_throws  # noqa: E402
from bandprec_catching.evaluation import catch_error  # noqa: E402
from bandprec_catching.physics import simulation as sim  # noqa: E402
from bandprec_catching.plan.planner import Catcher, Plan  # noqa: E402

from bandprec.training.plots import pyplot, save_figure  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _sections import write_section  # noqa: E402

RESTITUTIONS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7)  # below ≈ 0.023 the default contact time and step cannot go
FRICTIONS = (0.2, 0.5, 1.0)
RADII = (0.035, 0.0375, 0.04, 0.0425, 0.045)
GRID = [10, 10, 5, 10, 5, 2]
METHODS = ("none", "network", "kinematic")  # no refinement, the paper's, ours (the planner's default)


def bat_speeds(catcher: Catcher, plan: Plan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At each planned catch: the ball's speed, the bat's speed along the ball's velocity, and the most
    any joint velocity within the limits could give there (Σ_j |u·J_j| q̇*_j, u the ball's direction)."""
    from bandprec.model.robots import UR10_MAX_VELOCITY

    k = np.clip(np.floor(plan.t_catch / plan.dt).astype(int), 1, plan.q.shape[1] - 1)  # the interval of t_catch
    rows = np.arange(len(k))
    q = torch.from_numpy(plan.q[rows, k - 1])
    jac = catcher.task.kinematics.jacobian(q, catcher.task.frame)[:, :3].numpy()
    speed = np.linalg.norm(plan.v_catch, axis=1)
    u = plan.v_catch / speed[:, None]
    qdot = (plan.q[rows, k] - plan.q[rows, k - 1]) / plan.dt
    along = np.einsum("nk,nkd,nd->n", u, jac, qdot)
    reach = (np.abs(np.einsum("nk,nkd->nd", u, jac)) * UR10_MAX_VELOCITY).sum(1)
    return speed, along, reach


def run(plan: Plan, contact: sim.ContactConfig, workers: int, scene_config: SceneConfig | None = None):
    t0 = time.perf_counter()
    result = sim.simulate(plan, contact, scene_config, workers=workers)
    return result, time.perf_counter() - t0


def pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def share(hits: np.ndarray) -> str:
    """The percentage of true entries, or a dash for none."""
    return pct(float(np.mean(hits))) if len(hits) else "–"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", action="append", required=True, metavar="LABEL=PATH")
    parser.add_argument("--throws", type=int, default=1000)
    parser.add_argument("--grid-states", type=int, default=1000)
    parser.add_argument("--sweep-throws", type=int, default=500)
    parser.add_argument("--sweep-models", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="docs/results.md")
    parser.add_argument("--plot", default="docs/img/success_vs_error.png")
    parser.add_argument("--section", default="simulation", help="the section of --out to write")
    parser.add_argument("--rates-only", action="store_true", help="only the success-rate table (e.g. for more models)")
    args = parser.parse_args()
    models = [m.rsplit("=", 1) for m in args.model]
    if any(len(m) != 2 for m in models):
        parser.error("--model takes LABEL=PATH")
    contact = sim.ContactConfig()
    throws = sample_throws(args.throws, torch.Generator().manual_seed(0)).numpy()
    grid = Catching(test_grid=GRID).test_inputs().numpy()
    grid = grid[:: max(1, len(grid) // args.grid_states)][: args.grid_states]
    started = time.perf_counter()
    scene0 = Catcher.load(models[0][1]).task.scene
    lines = [
        "### Success rates of more models" if args.rates_only else "## Does the ball stay in the bat? (MuJoCo contact simulation)",
        "",
        "Regenerate with",
        "",
        "    .venv/bin/python benchmarks/catching_simulation.py " + " ".join(f'--model "{m}"' for m in args.model)
        + f" --throws {args.throws} --grid-states {args.grid_states} --sweep-throws {args.sweep_throws}"
        + f" --sweep-models {args.sweep_models} --workers {args.workers} --out {args.out} --plot {args.plot}"
        + (f" --section {args.section}" if args.section != "simulation" else "") + (" --rates-only" if args.rates_only else ""),
        "",
        "Each plan is executed in MuJoCo (`bandprec_catching.simulate`, docs/simulation.md): the bat, a ring of "
        f"{contact.segments} capsules, follows the plan's forward kinematics, the ball is a free sphere (r = "
        f"{scene0.r_ball * 1e3:.0f} mm, {scene0.ball_mass * 1e3:.0f} g). Default contact: restitution "
        f"{contact.restitution}, contact time {contact.contact_time * 1e3:.0f} ms, friction {contact.friction}, "
        f"rolling friction {contact.rolling_friction * 1e3:.1f} mm, step {contact.timestep * 1e3:.2f} ms. "
        f"*Caught*: the ball's centre stays within {contact.seat_tolerance * 1e3:.0f} mm of f(q_T) through a "
        f"{contact.hold} s hold at rest after the trajectory and ends slower than {contact.rest_speed} m/s.",
        "",
        f"### Success rate, default contact ({args.throws} random throws from the training distribution, seed 0; "
        f"{len(grid)} states of the 50 000-state test grid, every {max(1, 50000 // args.grid_states)}th)",
        "",
        "| model | random, raw | random, paper's refinement | random, ours | grid, raw | grid, paper's | grid, ours "
        "| impact speed (m/s), random, ours | normal part |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    main_plans: dict[str, tuple[Catcher, Plan, sim.SimulationResult]] = {}
    by_method: dict[str, tuple[Plan, sim.SimulationResult]] = {}  # the first model's random throws
    for n, (label, path) in enumerate(models):
        catcher = Catcher.load(path)
        cells, impact = [], ""
        for states, key in ((throws, "random"), (grid, "grid")):
            for method in METHODS:
                plan = catcher.plan(states[:, :3], states[:, 3:], refine=method)
                result, seconds = run(plan, contact, args.workers)
                print(f"{label} {key} refine={method}: {pct(result.success_rate)} {result.counts()} ({seconds:.0f} s)", flush=True)
                cells.append(f"{pct(result.success_rate)} ({result.served} served)")
                if key == "random" and n == 0:
                    by_method[method] = (plan, result)
                if key == "random" and method == "kinematic":
                    main_plans[label] = (catcher, plan, result)
                    t = result.touched
                    impact = f"{result.impact_speed[t].mean():.2f} | {result.impact_normal_speed[t].mean():.2f}"
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {impact} |")
    if args.rates_only:
        text = "\n".join(lines)
        write_section(args.out, args.section, text, title="# Catching: results")
        print(text)
        return

    lines += ["", f"### Against the restitution (plans with our refinement, the first {args.sweep_throws} random throws)", ""]
    lines += ["| model | " + " | ".join(f"e = {e}" for e in RESTITUTIONS) + " |", "|---|" + "---|" * len(RESTITUTIONS)]
    by_e: dict[float, sim.SimulationResult] = {}
    for label, _path in models[: args.sweep_models]:
        catcher, plan, _ = main_plans[label]
        sub = sim.subset(plan, np.arange(min(args.sweep_throws, len(plan.q))))
        cells = []
        for e in RESTITUTIONS:
            result, seconds = run(sub, dataclasses.replace(contact, restitution=e), args.workers)
            print(f"{label} e={e}: {pct(result.success_rate)} ({seconds:.0f} s)", flush=True)
            cells.append(pct(result.success_rate))
            if label == models[0][0]:
                by_e[e] = result
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    label0 = models[0][0]
    catcher, plan, full = main_plans[label0]
    sub = sim.subset(plan, np.arange(min(args.sweep_throws, len(plan.q))))
    lines += ["", f"### Against friction and ball radius ({label0}, our refinement, first {args.sweep_throws} random throws, "
              f"restitution {contact.restitution})", "", "| setting | success |", "|---|---|"]
    for mu in FRICTIONS:
        result, _ = run(sub, dataclasses.replace(contact, friction=mu), args.workers)
        lines.append(f"| friction {mu} | {pct(result.success_rate)} |")
    planned = catcher.task.scene.r_ball
    for r in RADII:
        result, _ = run(sub, contact, args.workers, dataclasses.replace(catcher.task.scene, r_ball=r))
        lines.append(f"| ball radius {r * 1e3:.1f} mm (plans made for {planned * 1e3:.1f} mm) | {pct(result.success_rate)} |")

    speed, along, reach = bat_speeds(catcher, plan)
    served = plan.served
    lines += [
        "",
        f"### The impact ({label0}, random throws, our refinement)",
        "",
        f"At the catch the ball moves at {speed[served].mean():.2f} m/s; the bat moves along the ball's velocity at "
        f"{along[served].mean():.2f} m/s (c_v = {catcher.task.options['velocity_factor']} asks for "
        f"{catcher.task.options['velocity_factor'] * speed[served].mean():.2f}), and with every joint at its velocity "
        f"limit in the best direction it could reach at most {reach[served].mean():.2f} m/s there (min "
        f"{reach[served].min():.2f}, max {reach[served].max():.2f}; for "
        f"{int((reach[served] >= speed[served]).sum())} of {int(served.sum())} throws as much as the ball's speed). "
        f"The bat meets the ball at {full.impact_speed[full.touched].mean():.2f} m/s relative, "
        f"{full.impact_normal_speed[full.touched].mean():.2f} m/s along the contact normals.",
    ]

    # success against the planned catch-position error (each refinement, default contact) and against
    # the off-axis distance at first contact (ours, three restitutions)
    bins = np.array([0, 2, 4, 6, 8, 10, 15, 20, 30, 1e9])
    centres = [(bins[b] + min(bins[b + 1], 40)) / 2 for b in range(len(bins) - 1)]

    def binned(ax, x: np.ndarray, result: sim.SimulationResult, label: str) -> None:
        idx = np.where(result.touched, np.digitize(x, bins) - 1, -1)  # served throws whose ball met the bat
        rate = [np.mean(result.verdict[idx == b] == sim.CAUGHT) if (idx == b).sum() >= 5 else np.nan for b in range(len(bins) - 1)]
        ax.plot(centres, 100 * np.array(rate), marker="o", label=label)

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    names = {"none": "no refinement", "network": "the paper's refinement", "kinematic": "our refinement"}
    for method, (p, result) in by_method.items():
        binned(axes[0], catch_error(catcher.task.geometry, p.trajectory()).numpy() * 1e3, result, f"{names[method]} (e = {contact.restitution})")
    for e, result in sorted(by_e.items()):
        if e in (0.05, 0.1, 0.3):
            binned(axes[1], result.contact_offset * 1e3, result, f"restitution {e}")
    axes[0].set(xlabel="catch-position error ‖f(q(t_catch)) − p_catch‖ (mm)", ylabel="caught (%)",
                title="success against the planned catch error")
    fig.suptitle(label0, fontsize=10)
    axes[1].set(xlabel="ball centre's distance from the bat axis at first contact (mm)", ylabel="caught (%)",
                title="… against the simulated off-axis distance")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
        ax.set_ylim(-3, 103)
    save_figure(fig, args.plot)
    idx = np.where(full.touched, np.digitize(full.contact_offset * 1e3, [3.0]), -1)
    lines += [
        "",
        f"![success against the error]({os.path.relpath(args.plot, Path(args.out).parent)})",
        "",
        f"The plot bins the random throws of {label0} that touched the bat (bins with ≥ 5 throws): on the left all "
        f"{args.throws} for each refinement at the default contact, on the right the first {args.sweep_throws} (our "
        f"refinement) at three restitutions. Of all {len(full.verdict)} at the default contact, "
        f"{share(full.verdict[idx == 0] == sim.CAUGHT)} of the "
        f"{int((idx == 0).sum())} whose ball met the bat within 3 mm of its axis were caught, "
        f"{share(full.verdict[idx == 1] == sim.CAUGHT)} of the {int((idx == 1).sum())} others.",
        "",
        f"Simulation took {time.perf_counter() - started:.0f} s in all on {platform.machine()} "
        f"({os.cpu_count()} cores, {args.workers} worker processes).",
    ]
    text = "\n".join(lines)
    write_section(args.out, args.section, text, title="# Catching: results")
    print(text)


if __name__ == "__main__":
    main()

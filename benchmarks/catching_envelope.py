r"""Catch success over the envelope of contact models (docs/simulation.md): the "envelope" section of docs/results.md.

    .venv/bin/python benchmarks/catching_envelope.py --model "LABEL=RUN_DIR_OR_MODEL_FILE" [--model ...] \\
        [--throws 200] [--compare-throws 100] [--engine mujoco] [--workers 2] [--out docs/results.md]

The first model's plans (random throws from the training distribution, seed 0, our refinement) are
simulated in every one of the 26 cells of ``envelope.default_envelope()`` with ``--throws`` throws,
the others with ``--compare-throws``. Written: the worst cell of every model, the first model's table,
its worst cell's failure modes, a plot of how many cells catch a throw against the impact speed and the
bat's tilt at the planned catch (docs/img/envelope_speed_tilt.png), and GIFs of the first throw caught in
the default cell and lost in the worst (docs/img/envelope_caught.gif, envelope_lost.gif; ``--gifs-only
CELL`` makes only these, for default_envelope()[CELL]).
"""

from __future__ import annotations

import argparse
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bandprec_catching.ball import sample_throws
from bandprec_catching.physics import envelope as env
from bandprec_catching.physics import simulation as sim
from bandprec_catching.pictures.figures import animate
from bandprec_catching.plan.planner import Catcher, Plan

from bandprec.training.plots import pyplot, save_figure

sys.path.insert(0, str(Path(__file__).parent))
from _sections import heading, publish  # noqa: E402

IMG = Path(__file__).resolve().parent.parent / "docs" / "img"


def tilt_at_catch(catcher: Catcher, plan: Plan) -> np.ndarray:
    """The bat axis's angle from the vertical at the planned catch (degrees)."""
    from bandprec_catching.interpolation import joint_path

    q = np.stack([joint_path(plan.q[i], plan.q_start, plan.dt, plan.t_catch[i : i + 1])[0] for i in range(len(plan.q))])
    axis = catcher.task.kinematics.z_axis(torch.from_numpy(q), catcher.task.frame).numpy()
    return np.degrees(np.arccos(np.clip(axis[:, 2], -1.0, 1.0)))


def plan_throws(catcher: Catcher, n: int) -> Plan:
    throws = sample_throws(n, torch.Generator().manual_seed(0)).numpy()
    return catcher.plan(throws[:, :3], throws[:, 3:])


def progress(label: str):
    start = time.monotonic()

    def report(done: int, total: int) -> None:
        if done == total or done % max(1, total // 10) < sim.CHUNK:
            print(f"  {label}: {done}/{total} throws, {time.monotonic() - start:.0f} s", file=sys.stderr, flush=True)

    return report


def write_gifs(plan: Plan, i: int, worst: env.Cell, engine: str) -> list[str]:
    """GIFs of throw ``i`` in the default cell and in ``worst``; their Markdown lines."""
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, cell in (("envelope_caught.gif", env.Cell()), ("envelope_lost.gif", worst)):
            one = sim.subset(plan, np.array([i]))
            rec = sim.simulate(one, cell.contact(), cell.scene(plan.scene), record=True, engine=engine)
            path = animate(one, 0, rec.recordings[0], Path(tmp) / name, cell.scene(plan.scene))
            shutil.copyfile(path, IMG / name)
            lines.append(f"![{name}](img/{name}) throw {i}, {cell.label}: {rec.verdict[0]}")
    return lines


def gifs_only(catcher: Catcher, throws: int, worst: env.Cell, engine: str) -> None:
    """The GIFs alone: the first throw caught in the default cell and lost in ``worst``."""
    plan = plan_throws(catcher, throws)
    for i in range(len(plan.q)):
        one = sim.subset(plan, np.array([i]))
        if sim.simulate(one, engine=engine).verdict[0] == sim.CAUGHT and sim.simulate(
            one, worst.contact(), worst.scene(plan.scene), engine=engine
        ).verdict[0] != sim.CAUGHT:
            print("\n".join(write_gifs(plan, i, worst, engine)))
            return
    print("no throw is caught in the default cell and lost in the other")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", action="append", required=True, metavar="LABEL=PATH")
    parser.add_argument("--throws", type=int, default=200)
    parser.add_argument("--compare-throws", type=int, default=100)
    parser.add_argument("--engine", choices=sim.ENGINES, default="mujoco")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", help="write the section envelope into this Markdown page")
    parser.add_argument("--gifs-only", type=int, metavar="CELL", help="only the GIFs: the first throw caught in the "
                        "default cell and lost in default_envelope()[CELL] (the first model, --throws throws)")
    args = parser.parse_args()
    cells = env.default_envelope()
    if args.gifs_only is not None:
        label, _, path = args.model[0].rpartition("=")
        gifs_only(Catcher.load(path or None), args.throws, cells[args.gifs_only], args.engine)
        return
    rows, first = [], None
    t0 = time.perf_counter()
    models = []
    for spec in args.model:  # every model loads before any is simulated
        label, _, path = spec.rpartition("=")
        models.append((label, Catcher.load(path or None)))
    for k, (label, catcher) in enumerate(models):
        plan = plan_throws(catcher, args.throws if k == 0 else args.compare_throws)
        result = env.simulate_envelope(plan, cells, engine=args.engine, workers=args.workers, progress=progress(label))
        cell, rate = result.worst
        default = result.results[cells.index(env.Cell())]
        rows.append(f"| {label} | {len(plan.q)} | **{100 * rate:.1f} %** ({cell.label}) | "
                     f"{100 * default.success_rate:.1f} % | {100 * result.rates.max():.1f} % | "
                     f"{100 * result.caught_everywhere().mean():.1f} % |")
        if k == 0:
            first = (label, catcher, plan, result)
    seconds = time.perf_counter() - t0
    label, catcher, plan, result = first
    worst_k = int(np.argmin(result.rates))
    worst = result.results[worst_k]
    default = result.results[cells.index(env.Cell())]
    caught_cells = np.sum([r.verdict == sim.CAUGHT for r in result.results], axis=0)
    tilt = tilt_at_catch(catcher, plan)
    speed = default.impact_speed
    touched = default.touched

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, x, name in ((axes[0], speed, "impact speed relative to the bat (m/s), default cell"),
                        (axes[1], tilt, "bat tilt from vertical at the planned catch (°)")):
        ax.scatter(x[touched], caught_cells[touched], s=10, alpha=0.5)
        ax.set_xlabel(name)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"cells (of {len(cells)}) in which the throw is caught")
    fig.suptitle(f"{label}: {len(plan.q)} random throws, {args.engine}")
    fig.tight_layout()
    save_figure(fig, IMG / "envelope_speed_tilt.png")

    pair = np.nonzero((worst.verdict != sim.CAUGHT) & (default.verdict == sim.CAUGHT))[0]
    gifs = write_gifs(plan, int(pair[0]), cells[worst_k], args.engine) if len(pair) else []

    bounced = worst.verdict == sim.BOUNCED
    arguments = (" ".join(f'--model "{m}"' for m in args.model)
                 + f" --throws {args.throws} --compare-throws {args.compare_throws} --engine {args.engine}")
    lines = [
        *heading("Robustness over the envelope of contact models", "catching_envelope.py", arguments, args.out),
        f"Random throws from the training distribution (seed 0), our refinement, {args.engine}, every cell of the "
        f"declared envelope ({len(cells)} cells, docs/simulation.md). The headline is the worst cell. "
        f"{seconds:.0f} s on {platform.machine()}, {args.workers} processes.",
        "",
        "| model | throws | worst cell | default cell (elliptic e 0.3 μ 0.5) | best cell | caught in every cell |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
        f"Every cell, {label}:",
        "",
        result.table(),
        "",
        f"Failure modes in the worst cell ({cells[worst_k].label}): {int(bounced.sum())} bounced out, "
        f"{int((worst.verdict == sim.MISSED).sum())} missed. Where the ball bounced out, its "
        f"first contact was {1e3 * np.median(worst.contact_offset[bounced]) if bounced.any() else 0:.1f} mm "
        f"off the bat axis (median), impact {np.median(worst.impact_speed[bounced]) if bounced.any() else 0:.2f} m/s "
        f"relative (normal part {np.median(worst.impact_normal_speed[bounced]) if bounced.any() else 0:.2f} m/s). "
        f"At the planned catch the bat is tilted {np.median(tilt):.0f}° from the vertical (median; "
        f"{tilt.min():.0f}–{tilt.max():.0f}°).",
        "",
        "![cells that catch a throw against its impact speed and the bat's tilt](img/envelope_speed_tilt.png)",
        "",
        *[g + "\n" for g in gifs],
    ]
    publish(lines, args.out, "envelope")


if __name__ == "__main__":
    main()

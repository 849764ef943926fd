r"""What makes a catch robust: a ball shot along the axis of a static bat, over the envelope's contact cells.

    .venv/bin/python benchmarks/static_bat.py [--tilts 0 10 20 30] [--speeds 2 3 4.2] [--out docs/results.md]

The bat (the ring of docs/simulation.md) stands still, tilted about the world x axis; the ball
starts 20 mm above its seat on the axis and moves at ``speed`` along the axis into it; the bat
holds still for 1 s after the impact (the verdicts of ``driver.drive``, 0.5 s hold). Each row
gives, per speed and tilt, in how many of the envelope's 18 contact cells (cone × restitution ×
friction, ``envelope.default_envelope``) the ball is caught; docs/img/static_bat.png plots it.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from bandprec_catching import SceneConfig
from bandprec_catching.physics import envelope as env
from bandprec_catching.physics import simulation as sim
from scipy.spatial.transform import Rotation

from bandprec.training.plots import pyplot, save_figure

sys.path.insert(0, str(Path(__file__).parent))
from _sections import heading, publish  # noqa: E402

SCENE = SceneConfig()
IMG = Path(__file__).resolve().parent.parent / "docs" / "img" / "static_bat.png"


def axial_impact(contact: sim.ContactConfig, tilt_deg: float, speed: float) -> str:
    """The verdict of a ball shot at ``speed`` along the axis of a static bat tilted by ``tilt_deg``."""
    simulator = sim.Simulator(SCENE, contact)
    times = contact.timestep * np.arange(int(round(1.5 / contact.timestep)) + 1)
    rotation = Rotation.from_rotvec([math.radians(tilt_deg), 0.0, 0.0]).as_matrix()
    position = np.repeat(np.array([[1.0, 0.3, 0.0]]), len(times), 0)
    axis = rotation[:, 2]
    seat = position[0] + axis * SCENE.ball_height
    out = simulator.drive(times, position, np.repeat(rotation[None], len(times), 0), seat + 0.02 * axis,
                          -speed * axis, 1.0, seat)
    return out.verdict


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tilts", type=float, nargs="+", default=[0.0, 10.0, 20.0, 30.0])
    parser.add_argument("--speeds", type=float, nargs="+", default=[2.0, 3.0, 4.2])
    parser.add_argument("--out")
    args = parser.parse_args()
    cells = [c for c in env.default_envelope() if c.r_ball is None and not c.bat_delay]
    header = " | ".join(f"{s:g} m/s" for s in args.speeds)
    arguments = "--tilts " + " ".join(f"{t:g}" for t in args.tilts) + " --speeds " + " ".join(f"{s:g}" for s in args.speeds)
    lines = [
        *heading("What makes a catch robust: axial impacts on a static bat", "static_bat.py", arguments, args.out),
        f"A ball shot along the axis of a static bat, tilted from the vertical; the cells (of {len(cells)}: "
        "cone × restitution × friction) in which it is caught, and the cells it is lost in.",
        "",
        f"| tilt | {header} | lost in (at {args.speeds[-1]:g} m/s) |",
        "|---|" + "---|" * len(args.speeds) + "---|",
    ]
    table = np.zeros((len(args.tilts), len(args.speeds)))
    for row, tilt in enumerate(args.tilts):
        counts, lost = [], []
        for speed in args.speeds:
            verdicts = [axial_impact(c.contact(), tilt, speed) for c in cells]
            counts.append(sum(v == sim.CAUGHT for v in verdicts))
            lost = [c.label for c, v in zip(cells, verdicts) if v != sim.CAUGHT]
        table[row] = counts
        lines.append(f"| {tilt:g}° | " + " | ".join(f"{n}/{len(cells)}" for n in counts) + f" | {'; '.join(lost) or '–'} |")
        print(lines[-1], flush=True)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for col, speed in enumerate(args.speeds):
        ax.plot(args.tilts, 100 * table[:, col] / len(cells), marker="o", label=f"{speed:g} m/s along the axis")
    ax.set_xlabel("bat tilt from the vertical (°)")
    ax.set_ylabel(f"contact cells (of {len(cells)}) that catch, %")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, IMG)
    lines += ["", f"![success against tilt and impact speed](img/{IMG.name})"]
    publish(lines, args.out, "static-bat")


if __name__ == "__main__":
    main()

"""``bandprec catch`` and ``bandprec simulate``: plan catches with a trained model (plugin subcommands)."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np

__all__ = ["add", "add_simulate"]


def add(subparsers: argparse._SubParsersAction) -> None:
    """Add ``catch`` to the ``bandprec`` command (entry point of the group ``bandprec.commands``)."""
    p = subparsers.add_parser(
        "catch", help="plan a catch for one throw",
        description="Plan a catch with a trained model and print a summary. Exit status: 0 if the plan is expected "
        "to catch, 3 if it is not (beyond --tolerance; its figures are printed), 1 if the throw cannot be served.",
    )
    p.add_argument(
        "--position", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"),
        help="ball position at t = 0 (m), in the world frame of the catching scene: z up, the UR10's base at "
        "(0.2, 0.3, -0.03) in the default scene (a model file carries its own; docs/catching.md)",
    )
    p.add_argument(
        "--velocity", type=float, nargs=3, required=True, metavar=("VX", "VY", "VZ"),
        help="ball velocity at t = 0 (m/s), in the same frame",
    )
    p.add_argument("--model", help="model file or run directory (default: the shipped model)")
    _refine_arguments(p)
    p.add_argument("--plot", metavar="DIR", help="simulate the catch and write catch.png, joints.png and catch.gif to DIR")
    p.add_argument("--html", metavar="FILE", help="write an interactive 3-D replay of the catch (one offline HTML file with "
                   "the robot's meshes), simulated in MuJoCo; needs pip install 'bandprec[viz]'")
    p.add_argument("--tolerance", type=float, default=None, metavar="MM",
                   help="the largest bat–ball distance at the catch of a plan expected to catch (default 20 mm); "
                   "beyond it the command exits with 3")
    _contact_arguments(p)
    p.set_defaults(func=_run)


def _check_output_file(path: str, flag: str) -> None:
    """Refuse an output file that could not be written (before any work is done)."""
    target = Path(path)
    parent = target.parent
    if target.is_dir():
        raise ValueError(f"{flag} {path}: is a directory, not a file")
    if not parent.is_dir():
        raise ValueError(f"{flag} {path}: there is no directory {parent}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: the directory {parent} is not writable")
    if target.exists() and not os.access(target, os.W_OK):
        raise ValueError(f"{flag} {path}: the file is not writable")


def _check_output_dir(path: str, flag: str) -> None:
    """Refuse an output directory that could not be made or written (before any work is done)."""
    target = Path(path)
    if target.exists() and not target.is_dir():
        raise ValueError(f"{flag} {path}: is not a directory")
    existing = target
    while not existing.exists():  # the directory is made with its parents: the nearest existing one must be writable
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{flag} {path}: {existing} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: the directory {existing} is not writable")


def _refine_arguments(p: argparse.ArgumentParser) -> None:
    from bandprec_catching.plan.refinement import METHODS

    p.add_argument("--refine", choices=METHODS, default="kinematic",
                   help="a-posteriori refinement (Sec. 5.5): ours (kinematic, the default), the paper's (network), "
                   "both, or none")
    p.add_argument("--no-refine", dest="refine", action="store_const", const="none", help="the same as --refine none")


def _contact_arguments(p: argparse.ArgumentParser, envelope: bool = False) -> None:
    from bandprec_catching.physics.contact import CONES
    from bandprec_catching.physics.simulation import ENGINES, ContactConfig

    d = ContactConfig()
    tail = "; given, only this setting is simulated, not the envelope" if envelope else ""
    p.add_argument("--restitution", type=float, default=None, help=f"ball–bat restitution (default {d.restitution}){tail}")
    p.add_argument("--friction", type=float, default=None, help=f"sliding friction (default {d.friction}){tail}")
    p.add_argument("--cone", choices=CONES, default=None, help=f"MuJoCo's friction cone (default {d.cone}){tail}")
    p.add_argument("--ball-radius", type=float, default=None, metavar="MM",
                   help=f"the simulated ball's radius in mm (default: the plan's, 40){tail}")
    p.add_argument("--bat-delay", type=float, default=None, metavar="MS",
                   help=f"the bat runs its plan this many ms late (< 0: early; default 0){tail}")
    p.add_argument("--engine", choices=ENGINES, default="mujoco",
                   help="physics engine: mujoco (default) or drake (hydroelastic; pip install 'bandprec-catching[drake]')")


def _cell(args: argparse.Namespace):
    """The contact setting of the command line (the defaults where a flag is not given)."""
    from bandprec_catching.physics.envelope import Cell

    d = Cell()
    for flag in ("restitution", "friction", "ball_radius", "bat_delay"):
        value = getattr(args, flag)
        if value is not None and not math.isfinite(value):
            raise ValueError(f"--{flag.replace('_', '-')} must be a finite number, got {value}")
    if args.ball_radius is not None and not 0 < args.ball_radius < 1000:
        raise ValueError(f"--ball-radius must be a positive number of millimetres, got {args.ball_radius}")
    cell = Cell(
        d.cone if args.cone is None else args.cone,
        d.restitution if args.restitution is None else args.restitution,
        d.friction if args.friction is None else args.friction,
        None if args.ball_radius is None else args.ball_radius * 1e-3,
        d.bat_delay if args.bat_delay is None else args.bat_delay * 1e-3,
    )
    cell.contact()  # the contact settings' ranges (ContactConfig), before any work is done
    return cell


def _single_cell(args: argparse.Namespace) -> bool:
    """Whether the command line names one contact setting."""
    return any(getattr(args, k) is not None for k in ("restitution", "friction", "cone", "ball_radius", "bat_delay"))


def add_simulate(subparsers: argparse._SubParsersAction) -> None:
    """Add ``simulate`` to the ``bandprec`` command (entry point of the group ``bandprec.commands``)."""
    p = subparsers.add_parser(
        "simulate", help="physics-check catches over the envelope of contact models",
        description="Plan catches for random throws from the training distribution (or the test grid) and "
        "simulate the ball–bat contact in MuJoCo (or Drake), in every cell of the declared envelope of contact "
        "models (friction cone × restitution × friction, ball radius, bat timing; docs/simulation.md) or in the one "
        "setting the contact flags name; prints the success rate of the worst cell.",
    )
    p.add_argument("model", nargs="?", help="model file or run directory (default: the shipped model)")
    p.add_argument("--throws", type=int, default=200, help="number of throws (default 200; the benchmark uses 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random throws (default 0)")
    p.add_argument("--grid", action="store_true", help="every k-th state of the task's test grid instead of random throws")
    _refine_arguments(p)
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    p.add_argument("--html", metavar="DIR", help="write interactive 3-D replays of the first throw of each verdict to DIR "
                   "(throw_0007_caught.html, …); needs pip install 'bandprec[viz]'")
    from bandprec_catching.physics.simulation import usable_cores

    p.add_argument("--workers", type=int, default=min(4, usable_cores()),
                   help="processes (default: the usable cores, at most 4; more than those are capped)")
    _contact_arguments(p, envelope=True)
    p.set_defaults(func=_simulate)


def _simulate(args: argparse.Namespace) -> int:
    import json
    import sys

    import torch

    from bandprec_catching.ball import sample_throws
    from bandprec_catching.physics.envelope import default_envelope, simulate_envelope
    from bandprec_catching.physics.simulation import usable_cores
    from bandprec_catching.plan.planner import Catcher

    if args.throws < 1:
        raise ValueError(f"--throws must be a positive number, got {args.throws}")
    if args.workers < 0:
        raise ValueError(f"--workers must be 0 or more, got {args.workers}")
    cores = usable_cores()
    if args.workers > cores:
        print(f"--workers {args.workers}: {cores} cores are usable here, so {cores} processes simulate", file=sys.stderr)
        args.workers = cores
    if args.json:
        _check_output_file(args.json, "--json")
    if args.html:
        from bandprec.viewer import require_meshcat

        _check_output_dir(args.html, "--html")
        require_meshcat()
    cells = [_cell(args)] if _single_cell(args) else default_envelope()
    catcher = Catcher.load(args.model)
    if args.grid:
        grid = catcher.task.test_inputs()
        throws = grid[:: max(1, len(grid) // args.throws)][: args.throws]
    else:
        throws = sample_throws(args.throws, torch.Generator().manual_seed(args.seed))
    throws = throws.numpy()
    plan = catcher.plan(throws[:, :3], throws[:, 3:], refine=args.refine)
    source = "test-grid states" if args.grid else f"random throws (seed {args.seed})"
    where = "1 contact setting" if len(cells) == 1 else f"the {len(cells)} cells of the envelope (docs/simulation.md)"
    print(f"{len(throws)} {source}, refinement {args.refine}, {args.engine}, {where}", flush=True)
    report = _Progress(sys.stderr)
    result = simulate_envelope(plan, cells, engine=args.engine, workers=args.workers, progress=report)
    report.close()
    if len(cells) > 1:
        print(result.table())
    cell, rate = result.worst
    touched = np.concatenate([r.touched for r in result.results])
    speeds = np.concatenate([r.impact_speed for r in result.results])[touched]
    normals = np.concatenate([r.impact_normal_speed for r in result.results])[touched]
    print(f"caught {100 * rate:.1f} % of {result.results[0].served} served throws in the worst cell ({cell.label})")
    if len(cells) == 1:
        for verdict, n in result.results[0].counts().items():
            print(f"  {verdict:12s} {n}")
    else:
        everywhere = result.caught_everywhere()
        print(f"caught in every cell: {int(everywhere.sum())} of {len(everywhere)} throws; "
              f"best cell {100 * result.rates.max():.1f} %")
    summary = {"throws": len(throws), "engine": args.engine, **result.summary(),
               "impact_speed_mean": float(speeds.mean()) if len(speeds) else 0.0,
               "impact_normal_speed_mean": float(normals.mean()) if len(normals) else 0.0}
    print(f"impact speed relative to the bat: mean {summary['impact_speed_mean']:.2f} m/s "
          f"(normal component {summary['impact_normal_speed_mean']:.2f} m/s)")
    if args.json:
        from bandprec.training.atomic import write_atomic

        write_atomic(args.json, (json.dumps(summary, indent=2) + "\n").encode())  # a failure names the file
    if args.html:
        from bandprec_catching.pictures.replay import write_replays

        worst = int(np.argmin(result.rates))
        for path in write_replays(plan, result.results[worst], args.html, cells[worst].contact()):
            print(f"written {path}")
    return 0


class _Progress:
    """Throws simulated so far, on one line of a terminal (else a line per tenth)."""

    def __init__(self, stream) -> None:
        import time

        self.stream, self.start, self.tty, self.shown = stream, time.monotonic(), stream.isatty(), -1

    def __call__(self, done: int, total: int) -> None:
        import time

        elapsed = time.monotonic() - self.start
        tenth = 10 * done // total
        if not self.tty and tenth == self.shown:
            return
        self.shown = tenth
        left = elapsed * (total - done) / done if done else 0.0
        text = f"simulated {done}/{total} throws ({100 * done / total:.0f} %), {elapsed:.0f} s, about {left:.0f} s left"
        self.stream.write(("\r" + text) if self.tty else text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _run(args: argparse.Namespace) -> int:
    import bandprec
    from bandprec_catching.plan.planner import CATCH_TOLERANCE, Catcher

    if args.plot:
        _check_output_dir(args.plot, "--plot")
    if args.html:
        from bandprec.viewer import require_meshcat

        _check_output_file(args.html, "--html")
        require_meshcat()
    tolerance = CATCH_TOLERANCE if args.tolerance is None else args.tolerance * 1e-3
    if not tolerance >= 0:
        raise ValueError(f"--tolerance must be a non-negative number of millimetres, got {args.tolerance}")
    cell = _cell(args)  # the contact flags are checked before any work is done
    catcher = Catcher.load(args.model)
    plan = catcher.plan(np.array([args.position]), np.array([args.velocity]), refine=args.refine, tolerance=tolerance)
    if not plan.served[0]:
        print(f"this throw cannot be served: {plan.reason[0]}")
        return 1
    traj = plan.trajectory()
    torque, velocity = bandprec.tasks.metrics.limit_ratios(catcher.task.robot, plan.dt, traj.q, traj.q_start)
    print(f"catch at t = {plan.t_catch[0]:.3f} s, ball at {np.round(plan.p_catch[0], 3).tolist()} m "
          f"moving {np.round(plan.v_catch[0], 2).tolist()} m/s")
    print(f"bat–ball distance at the catch: {1e3 * plan.catch_error[0]:.1f} mm")
    print(f"peak torque {100 * torque[0]:.0f} % and peak velocity {100 * velocity[0]:.0f} % of the limits")
    print(f"trajectory: {plan.q.shape[1]} knots at {1 / plan.dt:.0f} Hz from start {np.round(plan.q_start, 3).tolist()} rad")
    if args.plot or args.html:
        from bandprec_catching.physics.simulation import simulate

        result = simulate(plan, cell.contact(), cell.scene(plan.scene), record=True, engine=args.engine)
        recording = result.recordings[0] if result.recordings else None
        if result.touched[0]:
            print(f"simulated: {result.verdict[0]} (first contact at {result.first_contact[0]:.3f} s, "
                  f"impact {result.impact_speed[0]:.2f} m/s relative to the bat)")
        else:
            print(f"simulated: {result.verdict[0]}")
    if args.plot:
        from bandprec_catching.pictures.figures import save_pictures

        for path in save_pictures(plan, 0, recording, args.plot):
            print(f"written {path}")
    if args.html:
        from bandprec_catching.pictures.replay import replay_html

        replay = replay_html(plan, args.html, 0, result, contact=cell.contact())
        print(f"written {replay.path} ({replay.size / 1e6:.1f} MB, {replay.duration:.2f} s; open it in a browser)")
    if not plan.ok[0]:
        print(f"this plan is not expected to catch: {plan.reason[0]}")
        return 3
    return 0

"""The ``bandprec`` command: list tasks, train, evaluate; plugins add their own subcommands.

A plugin adds a subcommand through the entry-point group ``bandprec.commands``: the
entry point is a function ``add(subparsers)`` that adds a parser whose defaults set
``func`` to a callable taking the parsed arguments and returning an exit code.

Errors: an expected one (a :class:`bandprec.errors.BandprecError`, ``OSError``, ``FloatingPointError``,
``ImportError``, or a ``ValueError`` raised in bandprec's or a plugin's own code) is printed as one
line ``bandprec: error: …`` with exit code 2; anything else is an internal error (exit code 1,
``--traceback`` shows it). :mod:`bandprec.errors` states the rule in full.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import json
import os
import re
import shlex
import signal
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from bandprec._native.memory import keep_freed_memory
from bandprec.cli_report import COMMANDS_GROUP, one_line_warning, rank_exit, report
from bandprec.errors import CommandError

__all__ = ["CommandError", "main"]



def _path(value: str | None, what: str) -> Path | None:
    """``value`` as a path; an empty one (``--out ''``) is refused rather than read as the default."""
    if value is None:
        return None
    if not value.strip():
        raise CommandError(f"{what} must not be empty")
    return Path(value)


def _cmd_tasks(args: argparse.Namespace) -> int:
    from bandprec.tasks.registry import available_tasks

    tasks = available_tasks()
    if not tasks:
        print("no tasks installed (the task plugins are the distributions bandprec-reaching and bandprec-catching: "
              "pip install ./plugins/reaching ./plugins/catching from a clone; README, 'Install')")
        return 0
    width = max(len(n) for n in tasks)
    for name, description in tasks.items():
        print(f"{name:{width}s}  {description}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from bandprec._native import kernels
    from bandprec.cli_options import check_flags
    from bandprec.training.config import TrainConfig, load_config, resolve_config
    from bandprec.training.distributed import process_group, rank_environment
    from bandprec.training.launch import launch, launched
    from bandprec.training.resume import other_task
    from bandprec.training.rundir import RunDir, read_run_config
    from bandprec.training.train import train

    env = rank_environment()
    if kernels.mode() == "auto" and not kernels.available() and (env is None or env["RANK"] == 0):
        print(f"bandprec: warning: {kernels.why_unavailable()}", file=sys.stderr)  # no silent fallback
    check_flags(args)
    if args.nproc is not None and args.nproc < 1:
        raise CommandError(f"--nproc must be a positive number of processes, got {args.nproc}")
    if args.nproc is not None and env is not None and not launched():
        raise CommandError("--nproc starts the ranks itself; under torchrun leave it out (torchrun's --nproc-per-node)")
    run_dir = _path(args.out, "--out") or Path("runs") / args.task
    config_file = _path(args.config, "--config")
    data: dict = load_config(config_file) if config_file is not None else {}
    if isinstance(data.get("changes"), list):  # a resumed run's config.json: its record of resumes is no setting
        warnings.warn(f"{config_file}: its 'changes' (a resumed run's record) are left out: its settings are the "
                      "run's latest", stacklevel=1)
        del data["changes"]
    if "task" in data and data["task"] != args.task:
        raise CommandError(f"the config file names task {data['task']!r}, the command {args.task!r}")
    data["task"] = args.task
    for key in ("steps", "batch_size", "seed", "workers", "lr", "lr_decay", "lr_decay_every"):
        if getattr(args, key) is not None:
            data[key] = getattr(args, key)
    if args.no_precondition:
        data["precondition"] = False
    if args.resume and RunDir(run_dir).config.is_file() and config_file is None:
        saved, _changes = read_run_config(run_dir)  # the run's config; the flags change it (checked by train)
        if (problem := other_task(run_dir, saved, args.task)) is not None:  # before its options meet this task's
            raise CommandError(problem)
        data = {**saved, **{k: v for k, v in data.items() if k != "task"}}
    if args.option:  # -o KEY=VALUE: typed and checked against the task's options (recorded in config.json)
        from bandprec.cli_options import task_options

        data["task_options"] = task_options(args.task, args.option, data.get("task_options", {}))
    config: TrainConfig = resolve_config(data)
    if args.nproc is not None and args.nproc > 1 and not launched():  # checked here, then run by every rank
        if args.nproc > config.batch_size:
            raise CommandError(f"--nproc {args.nproc} exceeds the batch of {config.batch_size} samples: every rank "
                               "computes a slice of the batch")
        return launch(args.nproc, args.argv, entry=main)
    with process_group() as ranks:
        result = train(config, run_dir, resume=args.resume, progress=not args.quiet)
    if not ranks.lead:
        return 130 if result.interrupted else 0
    if result.interrupted:
        more = ["--nproc", str(ranks.world)] if ranks.world > 1 else []
        command = shlex.join(["bandprec", "train", args.task, "--out", str(run_dir), "--resume", *more])
        print(f"stopped at step {result.step}; continue with: {command}")
        return 130
    print(f"trained {config.task} for {result.step} steps; run directory: {run_dir}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from bandprec.training.sweep import SweepStopped, load_grid, sweep

    if args.nproc < 1:
        raise CommandError(f"--nproc must be a positive number of runs, got {args.nproc}")
    out = _path(args.out, "--out") or Path("runs") / f"sweep-{args.task}"
    base, grid = load_grid(_path(args.config, "--config"))
    try:
        table = sweep(args.task, base, grid, out, nproc=args.nproc, evaluate=not args.no_eval)
    except SweepStopped as stop:
        print(f"stopped; written {stop.table} with the runs so far; the same command continues the sweep")
        return 130
    print(f"written {table} and {table.with_suffix('.md')}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from bandprec.training.atomic import write_atomic
    from bandprec.training.rundir import RunDir, load_run
    from bandprec.training.runlock import RunLock

    run_dir = _path(args.run_dir, "the run directory")
    out = RunDir(run_dir).eval
    # locked: no run trains there while its model is evaluated and eval.json written
    with RunLock(run_dir, "eval", note=False) if RunDir(run_dir).config.is_file() else contextlib.nullcontext():
        config, task, model = load_run(run_dir)
        metrics = task.evaluate(model, task.test_inputs())
        write_atomic(out, (json.dumps(metrics, indent=2) + "\n").encode())  # before printing: `| head` may close stdout
    width = max(len(k) for k in metrics)
    print(f"{'metric':{width}s}  value")
    for k, v in metrics.items():
        print(f"{k:{width}s}  {v:.6g}")
    print(f"written to {out}")
    return 0


def _task_defaults(key: str) -> str:
    """The installed tasks' defaults of the TrainConfig field ``key`` (their ``default_train``), for ``train --help``."""
    from bandprec.tasks import registry
    from bandprec.training.config import TrainConfig

    registry.available_tasks()
    fallback = TrainConfig.__dataclass_fields__[key].default
    values = [f"{n} {getattr(f, 'default_train', {}).get(key, fallback):g}" for n, f in sorted(registry._registry.items())]
    return f"the task's: {', '.join(values)}" if values else f"{fallback:g}"


class _Parser(argparse.ArgumentParser):
    """argparse, taking a negative number in any float notation (``-9.254e-1``, ``-1e3``) for a value, not an
    option (argparse's own pattern knows only ``-1`` and ``-.5``); subparsers, plugins' included, are of this class."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self._negative_number_matcher = re.compile(r"^-(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$|^-(?:inf|nan)$", re.I)


def build_parser() -> argparse.ArgumentParser:
    from bandprec.tasks.registry import plugin_failed

    parser = _Parser(
        prog="bandprec", description="Learn robot trajectories from the model-based trajectory loss."
    )
    parser.add_argument("--traceback", action="store_true", help="show the full traceback of an error")
    parser.add_argument("--version", action=_Version, nargs=0, help="print the versions and the kernel path in use, and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("tasks", help="list the installed tasks", description="List the installed tasks.")
    p.set_defaults(func=_cmd_tasks)

    p = sub.add_parser(
        "info", help="versions, the kernel path in use and why, threads, installed tasks and engines",
        description="Print what this installation runs with: versions, the kernel path (compiled or Python) and why, "
        "the threads, the installed tasks and the optional engines (MuJoCo, Drake, meshcat).",
    )
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("train", help="train a task", description="Train a task; writes a run directory.")
    p.add_argument("task", help="task name (see: bandprec tasks)")
    p.add_argument("--steps", type=int, help=f"number of optimizer steps (default: {_task_defaults('steps')})")
    p.add_argument("--batch-size", type=int, metavar="B",
                   help=f"samples per step (default: {_task_defaults('batch_size')})")
    p.add_argument("-o", "--option", action="append", metavar="KEY=VALUE",
                   help="set a task option (repeatable; KEY.SUB=VALUE inside a mapping option), typed and checked "
                   "against the task's options and recorded in config.json; VALUE is JSON where not a plain string, "
                   "e.g. -o knots=100 -o weights.position=500 -o shoulder_lift_range=[-3,0.3]")
    p.add_argument("--config", help="JSON or TOML file with TrainConfig fields")
    p.add_argument("--out", help="run directory (default: runs/TASK)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--seed", type=int, help=f"random seed (default: {_task_defaults('seed')})")
    p.add_argument("--lr", type=float, help=f"learning rate (default: {_task_defaults('lr')}; "
                   "may change on --resume; the change is logged in config.json)")
    p.add_argument("--lr-decay", type=float, help="step schedule: the factor per --lr-decay-every steps "
                   f"(default: {_task_defaults('lr_decay')}; may change on resume)")
    p.add_argument("--lr-decay-every", type=int, help="step schedule: steps between decays "
                   f"(default: {_task_defaults('lr_decay_every')}; may change on resume)")
    p.add_argument("--workers", type=int, help="helper processes for the dynamics backward (default: 0 where "
                   "the compiled kernels are built, their threads use the cores; else 1 on ≥ 2 cores; see bandprec info)")
    p.add_argument("--nproc", type=int, metavar="N",
                   help="data-parallel ranks on this machine, each computing a slice of the batch (torch's elastic "
                   "launcher, gloo; replaces --workers; several machines: torchrun, docs/training.md)")
    p.add_argument("--no-precondition", action="store_true", help="plain gradient instead of H⁻¹g (for comparison)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser(
        "sweep", help="train a grid of configs as parallel runs",
        description="Train every combination of a grid of configs, N runs at a time (one process each), and write "
        "one comparison table, sweep.csv and sweep.md in --out (docs/training.md, 'Sweeps').",
    )
    p.add_argument("task", help="task name (see: bandprec tasks)")
    p.add_argument("--config", required=True, help='grid file (JSON or TOML): {"base": {...}, "grid": {"lr": [...], ...}}')
    p.add_argument("--nproc", type=int, default=1, metavar="N", help="runs at a time (default 1)")
    p.add_argument("--out", help="sweep directory: one run directory per combination, and the table (default: runs/sweep-TASK)")
    p.add_argument("--no-eval", action="store_true", help="leave the test-set metrics out of the table")
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("eval", help="evaluate a trained run", description="Print a run's test-set metrics; writes eval.json.")
    p.add_argument("run_dir", help="run directory written by bandprec train")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser(
        "show", help="replay a run's test-set trajectories in 3-D",
        description="Write an interactive 3-D replay of the first test-set trajectories of a trained run: one offline "
        "HTML file with the robot's meshes, the trajectories played one after another (needs pip install 'bandprec[viz]').",
    )
    p.add_argument("run_dir", help="run directory written by bandprec train")
    p.add_argument("--html", metavar="FILE", required=True, help="the HTML file to write")
    p.add_argument("--count", type=int, default=5, help="number of test-set trajectories (default 5)")
    p.add_argument("--urdf", help="the URDF with the robot's meshes (default: the ready-made UR10's or Panda's)")
    p.set_defaults(func=_cmd_show)

    p = sub.add_parser(
        "plot", help="draw a run's training curves",
        description="Draw the loss terms, the loss weights and the learning rate over the steps from a run's log.csv.",
    )
    p.add_argument("run_dir", help="run directory written by bandprec train")
    p.add_argument("--out", help="PNG file (default: RUN_DIR/training.png)")
    p.set_defaults(func=_cmd_plot)

    for ep in importlib.metadata.entry_points(group=COMMANDS_GROUP):
        try:
            ep.load()(sub)
        except Exception as exc:  # a broken plugin must not take the command down
            plugin_failed("command", ep.name, ep.value, exc)
    return parser


def _cmd_show(args: argparse.Namespace) -> int:
    from bandprec.viewer import replay_run

    run_dir = _path(args.run_dir, "the run directory")
    html = _path(args.html, "--html")
    options = {"urdf": _path(args.urdf, "--urdf")} if args.urdf else {}
    try:
        replay = replay_run(run_dir, html, count=args.count, **options)
    except ValueError as exc:  # the viewer's API words ("pass urdf=") in the command's
        if "pass urdf=" not in str(exc):
            raise
        raise CommandError(str(exc).replace("pass urdf=", "give it with --urdf FILE")) from None
    print(f"written {replay.path}: {replay.knots} robot poses, {replay.duration:.2f} s ({replay.size / 1e6:.1f} MB; "
          "open it in a browser)")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from bandprec.info import report

    print(report())
    return 0


class _Version(argparse.Action):
    """``--version``: bandprec's version, torch's, pinocchio's and the kernel path, computed only when asked."""

    def __call__(self, parser: argparse.ArgumentParser, *args: object, **kwargs: object) -> None:
        from bandprec.info import version_line

        print(version_line())
        parser.exit()


def _cmd_plot(args: argparse.Namespace) -> int:
    from bandprec.training.plots import plot_run

    _path(args.run_dir, "the run directory")
    _path(args.out, "--out")
    print(f"written {plot_run(args.run_dir, args.out)}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``bandprec`` command; returns the exit code. Called without ``argv`` (the console script,
    ``python -m bandprec``) it is the process's command: a Ctrl-C after it returned, while the interpreter exits,
    ends the process with exit code 130 (not a traceback, not the signal's status)."""
    try:
        return _main(argv)
    except KeyboardInterrupt:  # while an error was reported or the command returned
        return 130
    finally:
        if argv is None:
            with contextlib.suppress(ValueError):  # not the main thread
                signal.signal(signal.SIGINT, _interrupted_at_exit)


def _interrupted_at_exit(signum: int, frame: object) -> None:
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    os._exit(130)


def _main(argv: Sequence[str] | None) -> int:
    warnings.formatwarning = one_line_warning  # a command's warnings are one line each, without source lines
    try:  # loading the plugins' entry points takes a moment: a Ctrl-C then is no traceback either
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print("bandprec: interrupted", file=sys.stderr)
        return 130
    args.argv = list(sys.argv[1:] if argv is None else argv)
    keep_freed_memory()  # the command's own process: a backward ≈ 1.5 × faster (bandprec._native.memory)
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # here, not at exit: a closed pipe then raises where it is handled
        return rank_exit(code)
    except BrokenPipeError:  # the reader of our output went away (`bandprec eval … | head`): not an error
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes stdout at exit
        return 0
    except KeyboardInterrupt:
        if os.environ.get("RANK", "0") == "0":
            print("bandprec: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.traceback:
            raise
        return rank_exit(report(exc))


if __name__ == "__main__":
    sys.exit(main())

"""The ``bandprec`` command: list tasks, train, evaluate; plugins add their own subcommands.

A plugin adds a subcommand through the entry-point group ``bandprec.commands``: the
entry point is a function ``add(subparsers)`` that adds a parser whose defaults set
``func`` to a callable taking the parsed arguments and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main"]

COMMANDS_GROUP = "bandprec.commands"


class CommandError(Exception):
    """An error to report in one line, with exit code 2."""


def _cmd_tasks(args: argparse.Namespace) -> int:
    from .tasks import available_tasks

    tasks = available_tasks()
    if not tasks:
        print("no tasks installed (install e.g. plugins/reaching)")
        return 0
    width = max(len(n) for n in tasks)
    for name, description in tasks.items():
        print(f"{name:{width}s}  {description}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from .train import TrainConfig, load_config, resolve_config, train

    data: dict = load_config(args.config) if args.config else {}
    if "task" in data and data["task"] != args.task:
        raise CommandError(f"the config file names task {data['task']!r}, the command {args.task!r}")
    data["task"] = args.task
    for key in ("steps", "seed", "workers"):
        if getattr(args, key) is not None:
            data[key] = getattr(args, key)
    if args.no_precondition:
        data["precondition"] = False
    run_dir = Path(args.out) if args.out else Path("runs") / args.task
    if args.resume and (run_dir / "config.json").is_file() and not args.config:
        saved = json.loads((run_dir / "config.json").read_text())
        data = {**saved, **{k: v for k, v in data.items() if k != "task"}}
    config: TrainConfig = resolve_config(data)
    result = train(config, run_dir, resume=args.resume, progress=not args.quiet)
    if result.interrupted:
        print(f"stopped at step {result.step}; continue with: bandprec train {args.task} --out {run_dir} --resume")
        return 130
    print(f"trained {config.task} for {result.step} steps; run directory: {run_dir}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from .train import load_run

    config, task, model = load_run(args.run_dir)
    metrics = task.evaluate(model, task.test_inputs())
    width = max(len(k) for k in metrics)
    print(f"{'metric':{width}s}  value")
    for k, v in metrics.items():
        print(f"{k:{width}s}  {v:.6g}")
    out = Path(args.run_dir) / "eval.json"
    tmp = out.with_name(".eval.json.tmp")
    tmp.write_text(json.dumps(metrics, indent=2) + "\n")
    os.replace(tmp, out)
    print(f"written to {out}")
    return 0


def _default_steps() -> str:
    """The installed tasks' default run lengths, for ``train --help``."""
    from . import tasks
    from .train import TrainConfig

    tasks.available_tasks()
    fallback = TrainConfig.__dataclass_fields__["steps"].default
    lengths = [f"{n} {getattr(f, 'default_train', {}).get('steps', fallback)}" for n, f in sorted(tasks._registry.items())]
    return ", ".join(lengths) if lengths else f"{fallback}"


def build_parser() -> argparse.ArgumentParser:
    from .tasks import plugin_failed

    parser = argparse.ArgumentParser(
        prog="bandprec", description="Learn robot trajectories from the model-based trajectory loss."
    )
    parser.add_argument("--traceback", action="store_true", help="show the full traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("tasks", help="list the installed tasks", description="List the installed tasks.")
    p.set_defaults(func=_cmd_tasks)

    p = sub.add_parser("train", help="train a task", description="Train a task; writes a run directory.")
    p.add_argument("task", help="task name (see: bandprec tasks)")
    p.add_argument("--steps", type=int, help=f"number of optimizer steps (default: the task's; {_default_steps()})")
    p.add_argument("--config", help="JSON or TOML file with TrainConfig fields")
    p.add_argument("--out", help="run directory (default: runs/TASK)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument("--workers", type=int, help="helper processes for the dynamics backward (default: 1 on ≥ 2 cores)")
    p.add_argument("--no-precondition", action="store_true", help="plain gradient instead of H⁻¹g (for comparison)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("eval", help="evaluate a trained run", description="Print a run's test-set metrics; writes eval.json.")
    p.add_argument("run_dir", help="run directory written by bandprec train")
    p.set_defaults(func=_cmd_eval)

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


def _cmd_plot(args: argparse.Namespace) -> int:
    from .plots import plot_run

    print(f"written {plot_run(args.run_dir, args.out)}")
    return 0


def _one_line_warning(message: Warning | str, category: type[Warning], *args: object, **kwargs: object) -> str:
    return f"bandprec: warning: {message}\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``bandprec`` command; returns the exit code."""
    warnings.formatwarning = _one_line_warning  # a command's warnings are one line each, without source lines
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # the reader of our output went away (`bandprec eval … | head`): not an error
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes stdout at exit
        return 0
    except KeyboardInterrupt:
        print("bandprec: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.traceback:
            raise
        expected = isinstance(exc, (CommandError, ValueError, OSError, FloatingPointError, ImportError))
        kind = "error" if expected else f"internal error ({type(exc).__name__}; rerun with --traceback)"
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"bandprec: {kind}: {message}", file=sys.stderr)
        return 2 if expected else 1


if __name__ == "__main__":
    sys.exit(main())

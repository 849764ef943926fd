"""``bandprec sweep TASK --config grid.json --nproc N``: a grid of configs trained as parallel runs, one table.

The grid file is JSON or TOML: ``{"base": {TrainConfig fields}, "grid": {"lr": [1e-4, 5e-4], "trust_radius":
[0.05, 0.1], "task_options.velocity_factor": [0.2, 0.3]}}`` (a dotted key sets a task option); every combination
is one run, ``OUT/NAME`` (its varied values in the name). Runs are independent, so they share nothing: each is
one process of a :class:`concurrent.futures.ProcessPoolExecutor` (spawned, ``N`` at a time), which schedules
them, returns their rows and survives a run that fails (its row says why). A run directory that already holds
a run is resumed, so a sweep stopped by Ctrl-C continues where it stopped. The table, one row per run (the
varied values, the outcome, the last log row's loss terms, the test metrics), is written as ``sweep.csv`` and
``sweep.md`` (docs/training.md, "Sweeps").
"""

from __future__ import annotations

import concurrent.futures as futures
import contextlib
import csv
import io
import itertools
import multiprocessing
import os
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from bandprec._native import kernels
from bandprec.errors import ConfigError
from bandprec.training.atomic import write_atomic
from bandprec.training.config import load_config
from bandprec.training.runlock import RunLock

__all__ = ["SweepStopped", "expand_grid", "load_grid", "sweep"]

TABLE_CSV = "sweep.csv"
TABLE_MD = "sweep.md"
#: The marker a stopped sweep leaves in its directory while it stops, so that no queued run starts.
STOP_MARKER = ".stopping"


class SweepStopped(KeyboardInterrupt):
    """Ctrl-C stopped the sweep; its table (``table``) holds the runs so far."""

    def __init__(self, table: Path) -> None:
        super().__init__(str(table))
        self.table = table


def load_grid(path: str | os.PathLike[str]) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """A grid file's ``base`` config and ``grid`` (key → the values to try); ConfigError naming what is wrong."""
    data = load_config(path)
    unknown = sorted(set(data) - {"base", "grid"})
    if unknown:
        raise ConfigError(f"grid file {path}: unknown keys {unknown}; it holds 'base' (a config) and 'grid'")
    base, grid = data.get("base", {}), data.get("grid")
    if not isinstance(base, dict):
        raise ConfigError(f"grid file {path}: 'base' must be a mapping of TrainConfig fields")
    if not isinstance(grid, dict) or not grid:
        raise ConfigError(f"grid file {path}: 'grid' must map config keys to lists of values, e.g. {{\"lr\": [1e-4, 5e-4]}}")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"grid file {path}: grid.{key} must be a non-empty list of values")
    return base, grid


def expand_grid(base: Mapping[str, Any], grid: Mapping[str, Sequence[Any]]) -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
    """Every combination: (run name, the varied values, the full config mapping)."""
    keys = list(grid)
    runs = []
    for i, values in enumerate(itertools.product(*(grid[k] for k in keys))):
        varied = dict(zip(keys, values))
        data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
        for key, value in varied.items():
            if key.startswith("task_options."):
                data.setdefault("task_options", {})[key.split(".", 1)[1]] = value
            else:
                data[key] = value
        label = "_".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in varied.items())
        runs.append((f"{i:03d}_" + re.sub(r"[^A-Za-z0-9=._-]+", "-", label)[:80], varied, data))
    return runs


def _die_with(parent: int) -> None:
    """In a run process: end when the sweep's process ``parent`` ends, however it ends (``kill -9`` included), so
    that no run trains on and no queued run starts behind its back. Linux: the kernel sends SIGKILL
    (``PR_SET_PDEATHSIG``); elsewhere, and as a second line, a thread that watches the parent's pid."""
    import signal
    import threading
    import time

    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent ended before the line above
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="bandprec-sweep-parent", daemon=True).start()


def _register(factories: Mapping[str, Callable[..., Any]], parent: int | None = None) -> None:
    """In a run process: the tasks registered in the sweep's process (not only the installed ones); Ctrl-C is for
    the runs' own graceful stop (``train``), not for the pool's process; the process ends with its ``parent``."""
    import signal

    from bandprec.tasks.registry import register_task

    if parent is not None:
        _die_with(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name, factory in factories.items():
        register_task(name, factory)


def _run(data: dict[str, Any], run_dir: str, evaluate: bool) -> dict[str, Any]:
    """One run (in a pool process): train, or resume what is there; its row of the table."""
    from bandprec.training.config import resolve_config
    from bandprec.training.rundir import RunDir
    from bandprec.training.train import train

    row: dict[str, Any] = {}
    if (Path(run_dir).parent / STOP_MARKER).exists():  # queued before the sweep was stopped
        return {"status": "not run"}
    try:
        config = resolve_config(data)
        result = train(config, run_dir, resume=RunDir(run_dir).config.is_file(), progress=False, tensorboard=False)
        row["status"] = "stopped" if result.interrupted else "done"
        row["steps"] = result.step
        with open(RunDir(run_dir).log, newline="") as fh:
            last = list(csv.DictReader(fh))[-1:]
        row.update({k: float(v) for k, v in (last[0] if last else {}).items()
                    if k not in ("step", "lr") and not k.startswith(("w_", "x_")) and v != ""})
        if evaluate and not result.interrupted:
            result.model.eval()
            row.update({f"eval_{k}": v for k, v in result.task.evaluate(result.model, result.task.test_inputs()).items()})
    except KeyboardInterrupt:
        row["status"] = "interrupted"
    except Exception as exc:  # one failed run is a row of the table, not the end of the sweep
        text = str(exc).strip().splitlines()
        row["status"] = f"failed: {text[0] if text else type(exc).__name__}"
    return row


def sweep(task: str, base: Mapping[str, Any], grid: Mapping[str, Sequence[Any]], out: str | os.PathLike[str], *,
          nproc: int = 1, evaluate: bool = True, report: Callable[[str], None] = print) -> Path:
    """Train every combination of ``grid`` over ``base`` for ``task``, ``nproc`` runs at a time, into ``out``;
    returns the path of the table (``sweep.csv``; ``sweep.md`` beside it). Each run is one process with
    ``workers=0`` unless the grid sets ``workers``. Ctrl-C: the running runs stop gracefully, no other starts, the
    table is written and :class:`SweepStopped` raised."""
    from bandprec.tasks.registry import available_tasks, load_task

    if "task" in base and base["task"] != task:
        raise ConfigError(f"the grid's base names task {base['task']!r}, the command {task!r}")
    load_task(task, **dict(base.get("task_options", {})))  # an unknown task or a bad option: before any run
    available_tasks()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with RunLock(out, "sweep"):  # one sweep at a time in out: a second is refused, naming the first's pid
        return _sweep(task, base, grid, out, nproc, evaluate, report)


def _sweep(task: str, base: Mapping[str, Any], grid: Mapping[str, Sequence[Any]], out: Path, nproc: int,
           evaluate: bool, report: Callable[[str], None]) -> Path:
    """:func:`sweep` under the sweep directory's lock."""
    from bandprec.tasks.registry import _registry

    runs = expand_grid({"workers": 0, **base, "task": task}, grid)
    cores = kernels.usable_cores()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("BANDPREC_THREADS", str(max(1, cores // nproc)))
    rows: dict[str, dict[str, Any]] = {}
    stopped = False
    marker = out / STOP_MARKER
    marker.unlink(missing_ok=True)
    with futures.ProcessPoolExecutor(max_workers=nproc, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_register, initargs=({task: _registry[task]}, os.getpid())) as pool:
        pending = {pool.submit(_run, data, str(out / name), evaluate): name for name, _, data in runs}
        while pending:
            try:
                for done in futures.as_completed(list(pending)):
                    name = pending.pop(done)
                    rows[name] = done.result() if not done.cancelled() else {"status": "not run"}
                    report(f"{name}: {rows[name]['status']}")
            except KeyboardInterrupt:  # the runs got the Ctrl-C too: they checkpoint and stop; start no others
                stopped = True
                marker.touch()
                for fut in list(pending):
                    if fut.cancel():
                        rows[pending.pop(fut)] = {"status": "not run"}
            except futures.process.BrokenProcessPool as exc:
                for name in pending.values():
                    rows[name] = {"status": f"failed: its process ended ({exc})"}
                pending = {}
    marker.unlink(missing_ok=True)
    path = _write_table(out, [(name, varied, rows.get(name, {"status": "not run"})) for name, varied, _ in runs])
    if stopped:
        raise SweepStopped(path)
    return path


def _write_table(out: Path, rows: list[tuple[str, dict[str, Any], dict[str, Any]]]) -> Path:
    """``sweep.csv`` and ``sweep.md``: one row per run, the varied values first."""
    varied = list(rows[0][1]) if rows else []
    columns = ["run", *varied, "status", "steps"]
    for _, _, row in rows:
        columns += [k for k in row if k not in columns]
    table = [{"run": name, **values, **row} for name, values, row in rows]
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=columns)
    writer.writeheader()
    writer.writerows(table)
    write_atomic(out / TABLE_CSV, text.getvalue().encode())

    def cell(v: Any) -> str:
        return f"{v:.4g}" if isinstance(v, float) else ("" if v is None else str(v))

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in columns) + " |" for r in table]
    write_atomic(out / TABLE_MD, ("\n".join(lines) + "\n").encode())
    return out / TABLE_CSV

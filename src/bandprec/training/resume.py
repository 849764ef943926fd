"""Resuming a run: which config changes a resume may make, and the run directory's check before training.

A resume continues a run with the numbers of an uninterrupted one; only ``steps``, ``lr``, ``lr_decay`` and
``lr_decay_every`` may change (docs/runs.md, "Resume"), each change recorded under ``changes`` in ``config.json``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from bandprec.errors import CheckpointError
from bandprec.tasks.task import Task
from bandprec.training.config import TrainConfig, _plain
from bandprec.training.rundir import CONFIG, RunDir, _RunConfig, load_checkpoint, read_run_config
from bandprec.training.runlock import RunLock
from bandprec.training.runlog import read_log

__all__ = ["RESUME_MAY_CHANGE", "other_task", "prepare_run_dir", "resume_changes"]

#: The config fields a resume may change (each change is recorded under ``changes`` in ``config.json``);
#: any other difference would make another experiment.
RESUME_MAY_CHANGE = ("steps", "lr", "lr_decay", "lr_decay_every")


def show(value: Any) -> str:
    """A config value as printed in a resume's change line (JSON)."""
    return json.dumps(value)


def other_task(run_dir: Path | str, saved: dict[str, Any], task: str) -> str | None:
    """Why ``task`` cannot resume the run whose saved config is ``saved`` (another task's run), or None."""
    if saved.get("task") == task:
        return None
    return (f"{run_dir} holds a run of task {str(saved.get('task'))[:80]!r}, not {task!r}: resume it as that task, "
            f"or train {task!r} into another --out")


def _check_resume(run_dir: Path, config: TrainConfig, task: Task) -> _RunConfig:
    """Check that ``config`` may resume the run in ``run_dir``; returns the run's config and its changes."""
    if not RunDir(run_dir).config.is_file():
        raise CheckpointError(f"{run_dir} holds no run to resume (no {CONFIG})")
    saved, history = read_run_config(run_dir)
    if (problem := other_task(run_dir, saved, config.task)) is not None:
        raise CheckpointError(problem)
    mine = config.to_dict()
    for f in dataclasses.fields(TrainConfig):  # a key added after the run was made: the run had its default
        if f.name not in saved and f.default is not dataclasses.MISSING:
            saved[f.name] = f.default
    # a run of an older version recorded only the options it set: compare with the defaults filled in
    saved["task_options"] = _plain({**task.default_options, **saved.get("task_options", {})})
    mine["task_options"] = _plain({**task.default_options, **mine["task_options"]})
    differ = sorted(k for k in mine if k not in RESUME_MAY_CHANGE and saved.get(k) != mine[k])
    if differ:
        raise CheckpointError(
            f"the config differs from the run's in {differ}; on resume only {', '.join(RESUME_MAY_CHANGE)} may "
            "change (any other change makes another experiment: train a new run with another --out)"
        )
    if config.lr_schedule == "cosine" and saved.get("steps") != config.steps:
        raise CheckpointError(
            f"the run's cosine schedule spans its {saved.get('steps')} steps; with --steps {config.steps} the "
            "learning rate would jump to another curve. Resume with the run's steps, or train a new run"
        )
    return saved, history


def prepare_run_dir(
    run_dir: Path, config: TrainConfig, task: Task, resume: bool, lock: RunLock | None = None
) -> tuple[dict[str, Any] | None, _RunConfig | None]:
    """Create the run directory, or check it for a resume; returns the checkpoint to resume from and, on a
    resume, the run's saved config and changes. With ``lock`` (the run directory's), it is taken first: a second
    process in the same directory is refused before it looks at any file (:class:`~bandprec.training.runlock.RunDirBusy`)."""
    files = RunDir(run_dir)
    ckpt_path = files.checkpoint
    if lock is not None:
        if not resume:
            run_dir.mkdir(parents=True, exist_ok=True)
        if not resume or files.config.is_file():  # a resume of no run: refused below
            lock.acquire()
    if resume:
        saved = _check_resume(run_dir, config, task)
        checkpoint = load_checkpoint(ckpt_path) if ckpt_path.exists() else None
        if files.log.exists() or files.log.is_symlink():  # a damaged log: refused before anything is written
            step = checkpoint.get("step") if checkpoint is not None else 0
            read_log(files.log, step if isinstance(step, int) else 0)
        return checkpoint, saved
    if ckpt_path.exists() or files.model.exists():
        raise CheckpointError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    return None, None


def resume_changes(saved: dict[str, Any], config: TrainConfig, step: int) -> list[dict[str, Any]]:
    """The allowed fields that this resume changes, in the config's field order, as applied at ``step``."""
    mine = config.to_dict()
    return [
        {"step": step, "key": k, "old": saved.get(k), "new": mine[k]}
        for k in mine
        if k in RESUME_MAY_CHANGE and saved.get(k) != mine[k]
    ]

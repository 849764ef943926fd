"""The replay of a trained run: its first test-set trajectories with the task's own objects
(``bandprec show RUN_DIR --html FILE``)."""

from __future__ import annotations

import dataclasses
import errno
import os
from pathlib import Path
from typing import Any

from bandprec.viewer.objects import SceneObject
from bandprec.viewer.page import check_output_path, require_meshcat
from bandprec.viewer.replay import Replay, replay_html, segment_starts

__all__ = ["replay_run"]


def _refuse_run_file(run_dir: Path, out: Path) -> None:
    """Refuse to write the replay over one of the run's own files (``model.pt``, ``config.json``, …, their
    temporaries, the lock), by name or as the same file under another name; refuse a device or a link there."""
    from bandprec.errors import WriteError
    from bandprec.training.atomic import check_target
    from bandprec.training.rundir import RUN_FILES
    from bandprec.training.runlock import LOCK

    check_target(out)
    names = {*RUN_FILES, LOCK, *(f".{name}.tmp" for name in RUN_FILES)}
    inside = run_dir.is_dir() and out.parent.resolve() == run_dir.resolve() and out.name in names
    same = out.exists() and any((run_dir / n).exists() and os.path.samefile(out, run_dir / n) for n in names)
    if inside or same:
        raise WriteError(f"refusing to write the replay to {out}: it is a file of the run {run_dir} itself (give "
                         "another file name, e.g. replay.html)", errno.EEXIST)


def replay_run(
    run_dir: str | os.PathLike[str], path: str | os.PathLike[str], *, count: int = 5, gap: float = 0.5, **options: Any
) -> Replay:
    """Replay the first ``count`` test-set trajectories of a trained run (``bandprec show RUN_DIR --html FILE``).

    The run's task and model are loaded as ``bandprec eval`` does; a task may add its own objects
    with a method ``replay_objects(inputs, trajectory) -> list[list[SceneObject]]`` (one list per
    trajectory, times from that trajectory's start). ``options`` go to :func:`replay_html`.
    """
    import torch

    from bandprec.training.rundir import load_run

    out = check_output_path(path)
    _refuse_run_file(Path(run_dir), out)
    require_meshcat()
    if count < 1:
        raise ValueError(f"count must be ≥ 1, got {count}")
    config, task, model = load_run(run_dir)
    inputs = task.test_inputs()[:count]
    with torch.no_grad():
        traj = model(inputs)
    q = traj.q.detach().numpy()
    q_start = traj.q_start.detach().numpy()
    start = q_start[:, -1] if q_start.ndim == 3 else q_start
    extras: list[SceneObject] = []
    hook = getattr(task, "replay_objects", None)
    if hook is not None:
        starts = segment_starts([q.shape[1] + 1] * len(q), task.dt, gap)
        for n, (offset, objects) in enumerate(zip(starts, hook(inputs, traj))):
            until = offset + q.shape[1] * task.dt + max(gap, task.dt)  # shown until the next trajectory starts
            for obj in objects:
                moved = obj.shifted(offset)
                extras.append(dataclasses.replace(moved, name=f"{obj.name}_{n}", visible=moved.visible or (offset, until)))
    options.setdefault("title", f"{config.task}: {len(q)} test-set trajectories of {Path(run_dir).name}")
    return replay_html(task.robot, q, task.dt, out, start=start, extras=extras, gap=gap, **options)

"""The training loop: steps, learning-rate schedule, divergence checks, graceful stop, bit-exact resume (Sec. 5.4).

``train(config, run_dir, resume=True)`` continues from the checkpoint with the numbers of an uninterrupted run.
The checkpoint of step ``s`` is written only once the next step's loss, computed on its weights, has passed the
divergence checks. On resume ``steps``, ``lr``, ``lr_decay`` and ``lr_decay_every`` may change (recorded under
``changes`` in ``config.json``). The config is :mod:`bandprec.training.config`'s; the run's files, their atomic checked saves
and their loading are :mod:`bandprec.training.rundir`'s; the names this module held before the split stay importable from it.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import math
import os
import shlex
import signal
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from bandprec.errors import CheckpointError, ConfigError, CorruptFileError, DivergenceError, WriteError  # noqa: F401 (old home)
from bandprec.layer.dynamics_layer import DynamicsLayer
from bandprec.linalg.band import NotPositiveDefiniteError
from bandprec.tasks.registry import load_task
from bandprec.tasks.schedule import Schedule, check_lr_factors
from bandprec.tasks.task import Task
from bandprec.training.config import TrainConfig, build_layer, build_multipliers, load_config, resolve_config
from bandprec.training.distributed import Ranks
from bandprec.training.distributed import ranks as current_ranks
from bandprec.training.multipliers import SharedMultipliers
from bandprec.training.resume import RESUME_MAY_CHANGE, prepare_run_dir, resume_changes, show  # noqa: F401
from bandprec.training.rundir import (  # CHECKSUM, FINAL_MODEL, LOG: names this module held before the split
    CHECKPOINT,
    CHECKSUM,  # noqa: F401
    FINAL_MODEL,  # noqa: F401
    FORMAT,
    LOG,  # noqa: F401
    RunDir,
    _first_non_finite,
    load_checkpoint,
    load_run,
    read_run_config,
    save_atomic,
    write_run_config,
)
from bandprec.training.runlock import RunLock
from bandprec.training.runlog import RESUME_RETRY, RunLog
from bandprec.training.runlog import postfix as _postfix  # noqa: F401 (its home before)

__all__ = [
    "CheckpointError", "RunResult", "TrainConfig", "build_layer", "load_checkpoint", "load_config", "load_run",
    "read_run_config", "resolve_config", "save_atomic", "train",
]

#: A step whose loss exceeds this multiple of the median over the last BLOWUP_WINDOW steps stops the run.
BLOWUP_FACTOR = 1e3
BLOWUP_WINDOW = 100
#: Seconds within which a rank takes a second SIGINT or SIGTERM for the first one, forwarded by its launcher.
REPEAT_WINDOW = 2.0


@dataclass
class RunResult:
    """What :func:`train` returns."""

    run_dir: Path
    task: Task
    model: nn.Module
    step: int
    #: the run's schedule (``task.schedule()``), in its state after the last step
    schedule: Schedule | None = None
    interrupted: bool = False
    #: the config changes this resume made: ``{"step", "key", "old", "new"}`` each (also in ``config.json``)
    changes: list[dict[str, Any]] = field(default_factory=list)


def _make_optimizer(config: TrainConfig, groups: list[dict[str, Any]]) -> torch.optim.Optimizer:
    names = [g["name"] for g in groups if "name" in g]
    if len(set(names)) < len(names):
        raise ValueError(f"task {config.task!r}: its parameter groups' names repeat: {names}")
    if any("lr_scale" in g for g in groups):
        raise ValueError(
            f"task {config.task!r}: a parameter group sets 'lr_scale', which bandprec no longer reads: name the group "
            "and return its factor from the schedule's lr_factors(step) (docs/plugins.md, 'Schedules')"
        )
    for g in groups:
        g["lr"] = config.lr
    cls = getattr(torch.optim, config.optimizer)
    try:
        return cls(groups, **config.optimizer_options)
    except (TypeError, ValueError, RuntimeError) as exc:  # torch's own checks (Adam's betas in [0, 1), say)
        raise ConfigError(f"bad optimizer_options for {config.optimizer}: {str(exc)[:300]}") from None


def _lr_factor(config: TrainConfig, step: int) -> float:
    """The learning-rate schedule's factor for the step after ``step`` steps (step ``step + 1``)."""
    if config.lr_schedule == "step":
        return config.lr_decay ** (step // config.lr_decay_every)
    if config.lr_schedule == "cosine":
        return 0.5 * (1 + math.cos(math.pi * min(step, config.steps) / max(1, config.steps)))
    return 1.0


class _StopRequest:
    """SIGINT/SIGTERM during training: finish the step, checkpoint, stop (a second Ctrl-C aborts). In a rank of an
    elastic launch a repeat within :data:`REPEAT_WINDOW` s is the same Ctrl-C, forwarded by the launcher."""

    def __init__(self) -> None:
        self.requested = False
        self.first = 0.0
        self.window = REPEAT_WINDOW if "TORCHELASTIC_RUN_ID" in os.environ else 0.0

    @contextmanager
    def installed(self) -> Iterator[None]:
        def handler(signum: int, frame: Any) -> None:
            if self.requested:
                if time.monotonic() - self.first < self.window:
                    return
                raise KeyboardInterrupt
            self.requested, self.first = True, time.monotonic()

        previous = {}
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread: no graceful stop
            pass
        try:
            yield
        finally:
            for sig, old in previous.items():
                signal.signal(sig, old)


class _Diverged(FloatingPointError):
    """A step found the loss diverged (before updating the weights); :func:`train` adds how to resume."""


def train(
    config: TrainConfig,
    run_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    progress: bool = True,
    tensorboard: bool = True,
) -> RunResult:
    """Train ``config.task`` into ``run_dir`` (see the module docstring).

    With ``resume`` the run continues from its checkpoint; a changed ``steps``, ``lr``,
    ``lr_decay`` or ``lr_decay_every`` is printed and recorded under ``changes`` in
    ``config.json``. A diverged run raises :class:`~bandprec.errors.DivergenceError`, whose
    message names the command that resumes it with a lower learning rate.

    Inside a torch.distributed process group (``bandprec train --nproc N``, torchrun) every rank calls it: each
    computes its slice of the global batch, rank 0 alone prepares the run directory, writes the log and the
    checkpoints and prints (docs/training.md); each rank returns the same result.
    The run directory is locked for the run (:class:`~bandprec.training.runlock.RunLock`): another process is refused.
    """
    lock = RunLock(Path(run_dir), "resume" if resume else "train")  # rank 0 takes it in prepare_run_dir
    try:
        return _train(config, run_dir, lock, resume, progress, tensorboard)
    finally:
        lock.release()


def _train(config: TrainConfig, run_dir: Any, lock: RunLock, resume: bool, progress: bool, tensorboard: bool) -> RunResult:
    if isinstance(run_dir, str) and not run_dir.strip():
        raise ConfigError("the run directory must not be empty")
    config.validate()
    run_dir = Path(run_dir)
    files = RunDir(run_dir)
    task = load_task(config.task, **config.task_options)
    ranks = current_ranks()
    if ranks.world > config.batch_size:
        raise ConfigError(f"{ranks.world} ranks need a batch of at least {ranks.world} samples (batch_size is "
                          f"{config.batch_size}): every rank computes a slice of the batch")
    checkpoint, saved = ranks.lead_first(prepare_run_dir, run_dir, config, task, resume, lock if ranks.lead else None)

    torch.manual_seed(config.seed)
    model = task.build_model()
    optimizer = _make_optimizer(config, task.param_groups(model))
    schedule = task.schedule()
    group_names = {g["name"] for g in optimizer.param_groups if "name" in g}
    generator = torch.Generator().manual_seed(config.seed)
    start = 0
    if checkpoint is not None:
        try:
            model.load_state_dict(checkpoint["model"])
            optimizer.load_state_dict(checkpoint["optimizer"])
            generator.set_state(checkpoint["generator"])
            for g in optimizer.param_groups:  # a checkpoint of an older version: its groups carried lr_scale
                g.pop("lr_scale", None)
            schedule.load_state_dict(checkpoint["task"])
            start = int(checkpoint["step"])
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise CheckpointError(f"the checkpoint in {run_dir} does not fit this task's model: {exc}") from None
    # config.json only now, once the checkpoint fits: a refused resume leaves the run as it was
    changes = resume_changes(saved[0], config, start) if saved is not None else []
    if ranks.lead:
        write_run_config(run_dir, config, (saved[1] if saved is not None else []) + changes, retry=RESUME_RETRY)
        for c in changes:
            print(f"{run_dir}: resumed at step {c['step']}: {c['key']} {show(c['old'])} → {show(c['new'])}", flush=True)
    # ranks replace the layer's helper processes: each rank computes its slice in its own process
    layer = build_layer(task, config if ranks.world == 1 else dataclasses.replace(config, workers=0))
    multipliers = build_multipliers(layer, config)  # limits as constraints: their shared multipliers
    if multipliers is not None and checkpoint is not None:
        multipliers.load_state_dict(checkpoint.get("constraints", {}))

    def state(step: int) -> dict[str, Any]:
        """The checkpoint of ``step``: a copy, so that later steps leave it as it is."""
        return {
            "format": FORMAT,
            "step": step,
            "model": copy.deepcopy(model.state_dict()),
            "optimizer": copy.deepcopy(optimizer.state_dict()),
            "generator": generator.get_state(),
            "task": copy.deepcopy(schedule.state_dict()),  # the schedule's state (the key of older versions)
            "task_name": config.task,  # what the model is: a checkpoint loads as a model file (Catcher.load)
            "task_options": copy.deepcopy(config.task_options),
            **({"constraints": copy.deepcopy(multipliers.state_dict())} if multipliers is not None else {}),
        }

    saved_step = start if checkpoint is not None else None  # the step of the checkpoint on disk

    def write(checkpoint_state: dict[str, Any]) -> None:
        nonlocal saved_step
        if log is not None:  # rank 0 writes the run's files
            log.flush()
            save_atomic(checkpoint_state, files.checkpoint, retry=RESUME_RETRY)
        saved_step = checkpoint_state["step"]

    def diverged(reason: str) -> DivergenceError:
        held = (
            f"{CHECKPOINT} holds step {saved_step}, from before it"
            if saved_step is not None
            else "no checkpoint was written before it, so a resume starts again at step 0"
        )
        command = shlex.join(["bandprec", "train", config.task, "--out", str(run_dir), "--resume", "--lr", f"{config.lr / 10:g}"])
        return DivergenceError(f"{reason}; the run stopped, {held}; lower the learning rate and resume: {command}")

    log = RunLog(files.log, keep_until=start if resume else None, tensorboard=tensorboard) if ranks.lead else None
    stop = _StopRequest()
    bar = None
    if progress and ranks.lead:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, initial=start, desc=f"train {config.task}", unit="step", dynamic_ncols=True)
    step = start
    recent: collections.deque[float] = collections.deque(maxlen=BLOWUP_WINDOW)
    # The checkpoint of the last checkpoint step, written once the next step's loss (computed on its weights) has
    # passed the divergence checks: a blown-up state never overwrites the last good checkpoint.
    pending: dict[str, Any] | None = None
    t0 = time.perf_counter()
    try:
        with stop.installed():
            while step < config.steps and not ranks.any(stop.requested):  # the ranks stop at the same step
                factor = _lr_factor(config, step)
                lr_factors = schedule.lr_factors(step + 1)
                check_lr_factors(lr_factors, group_names, config.task)
                for g in optimizer.param_groups:
                    g["lr"] = config.lr * factor * lr_factors.get(g.get("name"), 1.0)
                try:
                    row = _train_step(task, schedule.weights(step + 1), model, layer, optimizer, generator, config, multipliers,
                                      step, recent, ranks)
                except _Diverged as exc:
                    raise diverged(str(exc)) from None
                if pending is not None:
                    write(pending)
                    pending = None
                step += 1
                schedule.update(step, row)
                extra = {f"x_{k}": float(v) for k, v in task.log_values(model).items()}
                row = {"step": step, "lr": config.lr * factor, **row, **extra, "time": time.perf_counter() - t0}
                if log is not None:
                    log.write(row)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(_postfix(row, task.term_units), refresh=False)
                if step % config.checkpoint_every == 0 and step < config.steps:
                    pending = state(step)
            if step != start and step != saved_step:  # the end, or a graceful stop: no next step checks this state
                last = pending if pending is not None else state(step)
                bad = _first_non_finite(last["model"])
                if bad is not None:
                    raise diverged(f"the weights became non-finite at step {step} ({bad})")
                write(last)
    finally:
        if bar is not None:
            bar.close()
        if log is not None:
            log.close()
        layer.close()
    if step >= config.steps and ranks.lead:
        save_atomic(
            {"format": FORMAT, "step": step, "task": config.task, "task_options": config.task_options,
             "model": model.state_dict()},
            files.model, retry=RESUME_RETRY,
        )
    return RunResult(run_dir, task, model, step, schedule, interrupted=step < config.steps, changes=changes)


def _check_blowup(recent: collections.deque[float], total: float, step: int) -> None:
    """Stop where the loss jumps far above its recent median: the optimizer's steps are too large."""
    if recent and total > BLOWUP_FACTOR * float(np.median(recent)):
        raise _Diverged(
            f"training diverged at step {step}: the loss {total:.3g} is over {BLOWUP_FACTOR:g} times its median "
            f"{float(np.median(recent)):.3g} over the last {len(recent)} steps"
        )
    recent.append(total)


def _train_step(
    task: Task,
    weights: Mapping[str, float],
    model: nn.Module,
    layer: DynamicsLayer,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    config: TrainConfig,
    multipliers: SharedMultipliers | None,
    step: int,
    recent: collections.deque[float],
    ranks: Ranks,
) -> dict[str, float]:
    """One optimizer step (step ``step + 1``) with the terms' ``weights``; raises :class:`_Diverged`, before
    touching the model's weights, where the loss diverged. Under several ranks each computes its slice of the
    global batch and the gradients are summed (:mod:`bandprec.training.distributed`); every rank takes the same decisions."""
    n, batch = step + 1, config.batch_size
    inputs = task.sample(batch, generator)[ranks.share(batch)]  # the global batch, drawn on every rank: a slice
    trajectory = model(inputs)
    problem = None
    if not (torch.isfinite(trajectory.q).all() and torch.isfinite(trajectory.q_start).all()):
        problem = f"the model's trajectory became non-finite at step {n}"
    else:
        try:
            # a fresh memory: the samples change every step, so it learns nothing; it hands the steps back
            memory = layer.new_memory()
            data = dict(trajectory.extras)
            if multipliers is not None:  # the bounds' shared shifts σ = λ/μ, and their weights μ
                data |= multipliers.data(*trajectory.q.shape)
                weights = {**weights, **multipliers.weights()}
            q_out, dyn = layer(trajectory.q, trajectory.q_start, data=data, memory=memory)
        except FloatingPointError as exc:  # finite, but so far out that the dynamics overflow
            problem = f"training diverged at step {n}: {exc}"
    problem = ranks.first(problem)
    if problem is not None:
        raise _Diverged(problem)
    terms = {**dyn, **task.loss_terms(inputs, trajectory, q_out)}
    missing = set(terms) - set(weights)
    if missing:
        raise ValueError(f"task {config.task!r} gives no weight for the terms {sorted(missing)}")
    if ranks.world == 1:
        total = sum(weights[k] * v.mean() for k, v in terms.items())
        value = float(total.detach())
        means = {k: float(v.detach().mean()) for k, v in terms.items()}
    else:  # this rank's share of the batch sum: the ranks' gradients add up to the single process's
        total = sum(weights[k] * (v.sum() / batch) for k, v in terms.items())
        sums = ranks.sum(torch.stack([v.detach().sum() for v in terms.values()]).to(torch.float64))
        means = {k: float(s) / batch for k, s in zip(terms, sums)}
        value = float(sum(weights[k] * means[k] for k in terms))
    if not math.isfinite(value):
        raise _Diverged(f"the loss became {value} at step {n}")
    _check_blowup(recent, value, n)
    optimizer.zero_grad(set_to_none=True)
    problem = None
    try:
        total.backward()
    except NotPositiveDefiniteError as exc:
        problem = f"training diverged at step {n} (loss {value:.3g}, {exc}; more damping may help)"
    except FloatingPointError as exc:  # the layer's gradient overflows
        problem = f"training diverged at step {n} (loss {value:.3g}): {exc}"
    params = [p for g in optimizer.param_groups for p in g["params"]]
    problem = ranks.sum_gradients(params, problem)
    if problem is not None:
        raise _Diverged(problem)
    if config.clip_grad_norm is not None:
        torch.nn.utils.clip_grad_norm_(params, config.clip_grad_norm)
    optimizer.step()
    row = {"total": value}
    if multipliers is not None:  # the dual-ascent step on the whole batch's plans (the same on every rank)
        parts = ranks.gather((trajectory.q.detach(), trajectory.q_start.detach()))
        row |= multipliers.update(task.robot, task.dt, *(torch.cat([p[i] for p in parts]) for i in (0, 1)))
    row.update({k: means[k] for k in terms if k not in layer.curvature_only})
    row.update({f"w_{k}": float(w) for k, w in weights.items()})
    steps = memory.last_steps
    if steps is not None:  # the step control: how many samples the trust region bounded, and their damping
        bounded, damping = ranks.concatenate(batch, steps.bounded, steps.damping)
        row["step_bounded"] = float(bounded.mean())
        row["step_damping"] = float(np.median(damping))
    return row


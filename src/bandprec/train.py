"""The generic trainer: steps, schedules, logs, atomic checkpoints and bit-exact resume (Sec. 5.4).

A run directory holds ``config.json``, ``log.csv`` (one row per step), ``checkpoint.pt``
(the latest, written atomically every ``checkpoint_every`` steps and at the end) and
``model.pt`` (the final model). ``train(config, run_dir, resume=True)`` continues from
the checkpoint and gives the same numbers as an uninterrupted run with the same seed.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import json
import math
import os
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

from .band import NotPositiveDefiniteError
from .layer import DynamicsLayer
from .residuals import default_residuals
from .tasks import Task, load_task
from .trust_region import TrustRegion

__all__ = [
    "CheckpointError",
    "RunResult",
    "TrainConfig",
    "build_layer",
    "load_checkpoint",
    "load_config",
    "load_run",
    "resolve_config",
    "save_atomic",
    "train",
]

#: A step whose loss exceeds this multiple of the median over the last BLOWUP_WINDOW steps stops the run.
BLOWUP_FACTOR = 1e3
BLOWUP_WINDOW = 100

CHECKPOINT = "checkpoint.pt"
FINAL_MODEL = "model.pt"
CONFIG = "config.json"
LOG = "log.csv"
FORMAT = 1


def _default_workers() -> int:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 1 if cores >= 2 else 0


@dataclass
class TrainConfig:
    """Everything that defines a run. Task defaults (``Task.default_train``) fill unset fields."""

    task: str
    task_options: dict[str, Any] = field(default_factory=dict)
    steps: int = 2000
    batch_size: int = 16
    optimizer: str = "SGD"
    optimizer_options: dict[str, Any] = field(default_factory=dict)
    lr: float = 5e-4
    lr_schedule: str = "step"  # "step": × lr_decay every lr_decay_every steps; "cosine"; "constant"
    lr_decay: float = 0.9
    lr_decay_every: int = 100
    clip_grad_norm: float | None = None  # clip the parameters' gradient to this norm before each step
    checkpoint_every: int = 100
    seed: int = 0
    precondition: bool = True
    damping: float = 0.0  # the smallest λ with the trust region; the fixed λ without one
    trust_radius: float | None = 0.1  # rad per knot (bandprec.TrustRegion); null: fixed damping
    start_gradient: str = "none"
    torque_limit_fraction: float = 0.9
    velocity_limit_fraction: float = 0.9
    workers: int = field(default_factory=_default_workers)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """A config from a mapping; unknown keys and wrong types raise ``ValueError``."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(data) - set(names)
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}; known: {sorted(names)}")
        if "task" not in data:
            raise ValueError("the config must name a task")
        config = cls(**data)
        config.validate()
        return config

    def validate(self) -> None:
        checks = [
            (isinstance(self.task, str) and self.task, "task must be a task name"),
            (isinstance(self.task_options, dict), "task_options must be a mapping"),
            (isinstance(self.optimizer_options, dict), "optimizer_options must be a mapping"),
            (_is_int(self.steps) and self.steps >= 0, f"steps must be a non-negative integer, got {self.steps!r}"),
            (
                _is_int(self.batch_size) and self.batch_size >= 1,
                f"batch_size must be a positive integer, got {self.batch_size!r}",
            ),
            (_is_num(self.lr) and self.lr > 0, f"lr must be positive, got {self.lr!r}"),
            (
                self.lr_schedule in ("step", "cosine", "constant"),
                f"lr_schedule must be step, cosine or constant, got {self.lr_schedule!r}",
            ),
            (_is_num(self.lr_decay) and 0 < self.lr_decay <= 1, f"lr_decay must lie in (0, 1], got {self.lr_decay!r}"),
            (_is_int(self.lr_decay_every) and self.lr_decay_every >= 1, "lr_decay_every must be a positive integer"),
            (_is_int(self.checkpoint_every) and self.checkpoint_every >= 1, "checkpoint_every must be a positive integer"),
            (
                self.clip_grad_norm is None or (_is_num(self.clip_grad_norm) and self.clip_grad_norm > 0),
                f"clip_grad_norm must be positive or null, got {self.clip_grad_norm!r}",
            ),
            (_is_int(self.seed), f"seed must be an integer, got {self.seed!r}"),
            (isinstance(self.precondition, bool), "precondition must be true or false"),
            (_is_num(self.damping) and self.damping >= 0, f"damping must be non-negative, got {self.damping!r}"),
            (
                self.trust_radius is None or (_is_num(self.trust_radius) and self.trust_radius > 0),
                f"trust_radius must be a positive number of radians per knot or null, got {self.trust_radius!r}",
            ),
            (self.start_gradient in ("none", "exact"), f"start_gradient must be none or exact, got {self.start_gradient!r}"),
            (_is_int(self.workers) and self.workers >= 0, f"workers must be a non-negative integer, got {self.workers!r}"),
            (hasattr(torch.optim, str(self.optimizer)), f"optimizer must name a torch.optim class, got {self.optimizer!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def resolve_config(data: Mapping[str, Any]) -> TrainConfig:
    """A config from a mapping, with the task's preferred settings (``Task.default_train``) under it."""
    if "task" not in data:
        raise ValueError("the config must name a task")
    options = data.get("task_options", {})
    if not isinstance(options, dict):
        raise ValueError("task_options must be a mapping")
    task = load_task(data["task"], **options)
    # the task's options in full, defaults included, so that config.json records what was trained
    return TrainConfig.from_dict({**dict(task.default_train), **dict(data), "task_options": _plain(task.options)})


def _plain(options: Mapping[str, Any]) -> dict[str, Any]:
    """A JSON-compatible copy of task options (tuples become lists, as JSON would read them back)."""
    return json.loads(json.dumps(dict(options)))


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a JSON or TOML config file into a mapping."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"config file not found: {path}")
    try:
        if path.suffix == ".toml":
            import tomllib

            return tomllib.loads(path.read_text())
        return json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot parse config file {path}: {exc}") from None


def build_layer(task: Task, config: TrainConfig) -> DynamicsLayer:
    """The dynamics layer of a run: the task's residual terms (or the paper's three) and its task residuals."""
    terms = task.residuals()
    if terms is None:
        terms = default_residuals(config.torque_limit_fraction, config.velocity_limit_fraction)
    return DynamicsLayer(
        task.robot,
        dt=task.dt,
        residuals=list(terms) + list(task.task_residuals()),
        damping=config.damping,
        trust_region=None if config.trust_radius is None else TrustRegion(radius=config.trust_radius),
        start_gradient=config.start_gradient,  # type: ignore[arg-type]
        precondition=config.precondition,
        workers=config.workers,
    )


class CheckpointError(ValueError):
    """A checkpoint or model file is missing, corrupt or from another run."""


def save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary file beside ``path``, fsync, then rename over ``path``."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a checkpoint or model file safely (``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no such file: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{path} is not a readable bandprec checkpoint: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a bandprec checkpoint of format {FORMAT}")
    return data


@dataclass
class RunResult:
    """What :func:`train` returns."""

    run_dir: Path
    task: Task
    model: nn.Module
    step: int
    interrupted: bool = False


def _make_optimizer(config: TrainConfig, groups: list[dict[str, Any]]) -> torch.optim.Optimizer:
    for g in groups:
        g.setdefault("lr_scale", 1.0)
        g["lr"] = config.lr * g["lr_scale"]
    cls = getattr(torch.optim, config.optimizer)
    try:
        return cls(groups, **config.optimizer_options)
    except TypeError as exc:
        raise ValueError(f"bad optimizer_options for {config.optimizer}: {exc}") from None


def _lr_factor(config: TrainConfig, step: int) -> float:
    if config.lr_schedule == "step":
        return config.lr_decay ** (step // config.lr_decay_every)
    if config.lr_schedule == "cosine":
        return 0.5 * (1 + math.cos(math.pi * min(step, config.steps) / max(1, config.steps)))
    return 1.0


class _StopRequest:
    """SIGINT/SIGTERM during training: finish the step, checkpoint, stop (a second Ctrl-C aborts)."""

    def __init__(self) -> None:
        self.requested = False

    @contextmanager
    def installed(self) -> Iterator[None]:
        def handler(signum: int, frame: Any) -> None:
            if self.requested:
                raise KeyboardInterrupt
            self.requested = True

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


def _prepare_run_dir(run_dir: Path, config: TrainConfig, task: Task, resume: bool) -> dict[str, Any] | None:
    """Create the run directory, or check it for a resume; returns the checkpoint to resume from."""
    ckpt_path = run_dir / CHECKPOINT
    if resume:
        if not (run_dir / CONFIG).is_file():
            raise CheckpointError(f"{run_dir} holds no run to resume (no {CONFIG})")
        saved = json.loads((run_dir / CONFIG).read_text())
        mine = config.to_dict()
        # a run of an older version recorded only the options it set: compare with the defaults filled in
        saved["task_options"] = _plain({**task.default_options, **saved.get("task_options", {})})
        mine["task_options"] = _plain({**task.default_options, **mine["task_options"]})
        differ = sorted(k for k in mine if k != "steps" and saved.get(k) != mine[k])
        if differ:
            raise CheckpointError(f"the config differs from the run's in {differ}; only steps may change on resume")
        if config.lr_schedule == "cosine" and saved.get("steps") != config.steps:
            raise CheckpointError(
                f"the run's cosine schedule spans its {saved.get('steps')} steps; with --steps {config.steps} the "
                "learning rate would jump to another curve. Resume with the run's steps, or train a new run"
            )
        return load_checkpoint(ckpt_path) if ckpt_path.exists() else None
    if ckpt_path.exists() or (run_dir / FINAL_MODEL).exists():
        raise CheckpointError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    return None


def _write_config(run_dir: Path, config: TrainConfig) -> None:
    tmp = run_dir / f".{CONFIG}.tmp"
    tmp.write_text(json.dumps(config.to_dict(), indent=2, sort_keys=True) + "\n")
    os.replace(tmp, run_dir / CONFIG)


class _Log:
    """The per-step CSV log (and TensorBoard, when installed), only ever appended to.

    On a resume the rows after the checkpoint are dropped by writing the rows kept to a
    temporary file and renaming it over the log, so that a kill at any moment leaves either
    the old log or the new one, never a truncated one.
    """

    def __init__(self, path: Path, keep_until: int | None, tensorboard: bool) -> None:
        self.path = path
        self.columns: list[str] | None = None
        if keep_until is None or not path.exists():
            path.write_text("")  # a new run: an empty log
        else:  # resume: drop steps after the checkpoint, atomically
            with open(path, newline="") as fh:
                reader = csv.DictReader(fh)
                self.columns = reader.fieldnames and list(reader.fieldnames)
                rows = [r for r in reader if int(r["step"]) <= keep_until]
            tmp = path.with_name(f".{path.name}.tmp")
            with open(tmp, "w", newline="") as fh:
                if self.columns:
                    writer = csv.DictWriter(fh, fieldnames=self.columns)
                    writer.writeheader()
                    writer.writerows(rows)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        self.fh = open(path, "a", newline="")  # noqa: SIM115 - open for the run, closed by close()
        self.writer: csv.DictWriter | None = None
        if self.columns:
            self._start_writer(self.columns)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(path.parent / "tensorboard"))
            except Exception:  # TensorBoard is optional
                self.tb = None

    def _start_writer(self, columns: list[str]) -> None:
        self.columns = columns
        self.writer = csv.DictWriter(self.fh, fieldnames=columns, extrasaction="ignore")
        if self.fh.tell() == 0:
            self.writer.writeheader()

    def write(self, row: dict[str, float]) -> None:
        if self.writer is None:
            self._start_writer(list(row))
        self.writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})  # type: ignore[union-attr]
        if self.tb is not None:
            for k, v in row.items():
                if k != "step":
                    self.tb.add_scalar(k, v, int(row["step"]))

    def flush(self) -> None:
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self) -> None:
        self.fh.close()
        if self.tb is not None:
            self.tb.close()


def train(
    config: TrainConfig,
    run_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    progress: bool = True,
    tensorboard: bool = True,
) -> RunResult:
    """Train ``config.task`` into ``run_dir`` (see the module docstring)."""
    config.validate()
    run_dir = Path(run_dir)
    task = load_task(config.task, **config.task_options)
    checkpoint = _prepare_run_dir(run_dir, config, task, resume)
    _write_config(run_dir, config)

    torch.manual_seed(config.seed)
    model = task.build_model()
    optimizer = _make_optimizer(config, task.param_groups(model))
    generator = torch.Generator().manual_seed(config.seed)
    layer = build_layer(task, config)
    start = 0
    if checkpoint is not None:
        try:
            model.load_state_dict(checkpoint["model"])
            optimizer.load_state_dict(checkpoint["optimizer"])
            generator.set_state(checkpoint["generator"])
            task.load_state_dict(checkpoint["task"])
            start = int(checkpoint["step"])
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise CheckpointError(f"the checkpoint in {run_dir} does not fit this task's model: {exc}") from None

    def save(step: int) -> None:
        state = {
            "format": FORMAT,
            "step": step,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "generator": generator.get_state(),
            "task": task.state_dict(),
        }
        log.flush()
        save_atomic(state, run_dir / CHECKPOINT)

    log = _Log(run_dir / LOG, keep_until=start if resume else None, tensorboard=tensorboard)
    stop = _StopRequest()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, initial=start, desc=f"train {config.task}", unit="step", dynamic_ncols=True)
    step = start
    recent: collections.deque[float] = collections.deque(maxlen=BLOWUP_WINDOW)
    t0 = time.perf_counter()
    try:
        with stop.installed():
            while step < config.steps and not stop.requested:
                factor = _lr_factor(config, step)
                for g in optimizer.param_groups:
                    g["lr"] = config.lr * factor * g.get("lr_scale", 1.0)
                row = _train_step(task, model, layer, optimizer, generator, config, step)
                _check_blowup(recent, row["total"], step + 1)
                step += 1
                task.after_step(step, row, optimizer)
                extra = {f"x_{k}": float(v) for k, v in task.log_values(model).items()}
                row = {"step": step, "lr": config.lr * factor, **row, **extra, "time": time.perf_counter() - t0}
                log.write(row)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(_postfix(row), refresh=False)
                if step % config.checkpoint_every == 0 or step == config.steps:
                    save(step)
            if step != start and step % config.checkpoint_every != 0 and step != config.steps:
                save(step)  # a graceful stop
    finally:
        if bar is not None:
            bar.close()
        log.close()
        layer.close()
    if step >= config.steps:
        save_atomic(
            {"format": FORMAT, "step": step, "task": config.task, "model": model.state_dict()}, run_dir / FINAL_MODEL
        )
    return RunResult(run_dir, task, model, step, interrupted=stop.requested)


def _check_blowup(recent: collections.deque[float], total: float, step: int) -> None:
    """Stop where the loss jumps far above its recent median: the optimizer's steps are too large."""
    if recent and total > BLOWUP_FACTOR * float(np.median(recent)):
        raise FloatingPointError(
            f"training diverged at step {step}: the loss {total:.3g} is over {BLOWUP_FACTOR:g} times its median "
            f"{float(np.median(recent)):.3g} over the last {len(recent)} steps; lower the learning rate"
        )
    recent.append(total)


def _train_step(
    task: Task,
    model: nn.Module,
    layer: DynamicsLayer,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    config: TrainConfig,
    step: int,
) -> dict[str, float]:
    inputs = task.sample(config.batch_size, generator)
    trajectory = model(inputs)
    if not (torch.isfinite(trajectory.q).all() and torch.isfinite(trajectory.q_start).all()):
        raise FloatingPointError(f"the model's trajectory became non-finite at step {step + 1}; lower the learning rate")
    q_out, dyn = layer(trajectory.q, trajectory.q_start, data=trajectory.extras)
    terms = {**dyn, **task.loss_terms(inputs, trajectory, q_out)}
    weights = task.weights(step)
    missing = set(terms) - set(weights)
    if missing:
        raise ValueError(f"task {config.task!r} gives no weight for the terms {sorted(missing)}")
    total = sum(weights[k] * v.mean() for k, v in terms.items())
    optimizer.zero_grad(set_to_none=True)
    if not math.isfinite(float(total.detach())):
        raise FloatingPointError(f"the loss became {float(total.detach())} at step {step + 1}; lower the learning rate")
    try:
        total.backward()
    except NotPositiveDefiniteError as exc:
        raise FloatingPointError(
            f"training diverged at step {step + 1} (loss {float(total.detach()):.3g}, {exc}); "
            "lower the learning rate or add damping"
        ) from None
    if config.clip_grad_norm is not None:
        params = [p for g in optimizer.param_groups for p in g["params"]]
        torch.nn.utils.clip_grad_norm_(params, config.clip_grad_norm)
    optimizer.step()
    row = {"total": float(total.detach())}
    row.update({k: float(v.detach().mean()) for k, v in terms.items() if k not in layer.curvature_only})
    row.update({f"w_{k}": float(w) for k, w in weights.items()})
    steps = layer.last_steps
    if steps is not None:  # the step control: how many samples the trust region bounded, and their damping
        row["step_bounded"] = float(steps.bounded.mean())
        row["step_damping"] = float(np.median(steps.damping))
    return row


def _postfix(row: Mapping[str, float]) -> str:
    skip = {"step", "lr", "time"}
    return " ".join(
        f"{k}={v:.3g}" for k, v in row.items() if k not in skip and not k.startswith(("w_", "x_", "step_"))
    )


def load_run(run_dir: str | os.PathLike[str]) -> tuple[TrainConfig, Task, nn.Module]:
    """The config, task and trained model of a finished run (``model.pt``, else the checkpoint)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"no such run directory: {run_dir}")
    if not (run_dir / CONFIG).is_file():
        raise CheckpointError(f"{run_dir} is not a bandprec run directory (no {CONFIG})")
    try:
        config = TrainConfig.from_dict(json.loads((run_dir / CONFIG).read_text()))
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{run_dir / CONFIG} is not a valid run config: {exc}") from None
    task = load_task(config.task, **config.task_options)
    path = run_dir / FINAL_MODEL
    if not path.exists():
        path = run_dir / CHECKPOINT
    state = load_checkpoint(path)
    model = task.build_model()
    try:
        model.load_state_dict(state["model"])
    except (KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{path} does not fit the model of task {config.task!r}: {str(exc).splitlines()[0]}") from None
    model.eval()
    return config, task, model

"""The settings of a training run: :class:`TrainConfig`, filled from the task's defaults and read from config files.

``resolve_config`` puts a task's preferred settings (``Task.default_train``) under a mapping of
fields and records the task's options in full; ``load_config`` reads a JSON or TOML file. Every
invalid config raises :class:`~bandprec.errors.ConfigError` naming the field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from bandprec._native import kernels
from bandprec.errors import ConfigError
from bandprec.layer.dynamics_layer import DynamicsLayer
from bandprec.linalg.trust_region import TrustRegion
from bandprec.residuals.constraints import Bound, default_bounds
from bandprec.residuals.dynamics_terms import TorqueEffort, default_residuals
from bandprec.tasks.registry import load_task
from bandprec.tasks.task import Task
from bandprec.training.multipliers import SharedMultipliers

__all__ = ["TrainConfig", "build_layer", "load_config", "resolve_config"]


def _default_workers() -> int:
    """0 where the compiled kernels are built (their threads use the cores already: catching trained at 17.16
    steps/s against 16.54 with one helper, docs/training.md); else one helper process on ≥ 2 cores."""
    if kernels.mode() != "python" and kernels.available():
        return 0
    cores = kernels.usable_cores()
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
    # "penalty": the paper's soft limits (eqs. 9, 10); "constraints": the robot's torque, velocity and position limits
    # as constraints at constraint_fraction of each, multipliers shared by the samples (bandprec.training.multipliers)
    limits: str = "penalty"
    constraint_fraction: float = 0.95
    constraint_penalty: float = 100.0
    dual_rate: float = 1.0
    workers: int = field(default_factory=_default_workers)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """A config from a mapping; unknown keys and wrong types raise :class:`~bandprec.errors.ConfigError`."""
        _check_mapping(data)
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(data) - set(names)
        if unknown:
            raise ConfigError(f"unknown config keys {_show(sorted(map(str, unknown)))}; known: {sorted(names)}")
        if "task" not in data:
            raise ConfigError("the config must name a task")
        config = cls(**data)
        config.validate()
        return config

    def validate(self) -> None:
        """Raise :class:`~bandprec.errors.ConfigError` naming the first invalid field."""
        checks = [
            (isinstance(self.task, str) and self.task, "task must be a task name"),
            (isinstance(self.task_options, dict), "task_options must be a mapping"),
            (isinstance(self.optimizer_options, dict), "optimizer_options must be a mapping"),
            (_is_int(self.steps) and self.steps >= 0, f"steps must be a non-negative integer, got {_show(self.steps)}"),
            (
                _is_int(self.batch_size) and self.batch_size >= 1,
                f"batch_size must be a positive integer, got {_show(self.batch_size)}",
            ),
            (_is_num(self.lr) and self.lr > 0, f"lr must be positive, got {_show(self.lr)}"),
            (
                _is_num(self.torque_limit_fraction) and 0 <= self.torque_limit_fraction < 1,
                f"torque_limit_fraction must lie in [0, 1), got {_show(self.torque_limit_fraction)}",
            ),
            (
                _is_num(self.velocity_limit_fraction) and 0 <= self.velocity_limit_fraction < 1,
                f"velocity_limit_fraction must lie in [0, 1), got {_show(self.velocity_limit_fraction)}",
            ),
            (self.limits in ("penalty", "constraints"), f"limits must be penalty or constraints, got {_show(self.limits)}"),
            (
                _is_num(self.constraint_fraction) and 0 < self.constraint_fraction <= 1,
                f"constraint_fraction must lie in (0, 1], got {_show(self.constraint_fraction)}",
            ),
            (
                _is_num(self.constraint_penalty) and 0 < self.constraint_penalty < math.inf,
                f"constraint_penalty must be a positive number, got {_show(self.constraint_penalty)}",
            ),
            (_is_num(self.dual_rate) and 0 < self.dual_rate <= 1, f"dual_rate must lie in (0, 1], got {_show(self.dual_rate)}"),
            (
                self.lr_schedule in ("step", "cosine", "constant"),
                f"lr_schedule must be step, cosine or constant, got {_show(self.lr_schedule)}",
            ),
            (_is_num(self.lr_decay) and 0 < self.lr_decay <= 1, f"lr_decay must lie in (0, 1], got {_show(self.lr_decay)}"),
            (_is_int(self.lr_decay_every) and self.lr_decay_every >= 1, "lr_decay_every must be a positive integer"),
            (_is_int(self.checkpoint_every) and self.checkpoint_every >= 1, "checkpoint_every must be a positive integer"),
            (
                self.clip_grad_norm is None or (_is_num(self.clip_grad_norm) and self.clip_grad_norm > 0),
                f"clip_grad_norm must be positive or null, got {_show(self.clip_grad_norm)}",
            ),
            (
                _is_int(self.seed) and SEED_RANGE[0] <= self.seed < SEED_RANGE[1],
                f"seed must be an integer in [-2**63, 2**64) (torch's seeds), got {_show(self.seed)}",
            ),
            (isinstance(self.precondition, bool), "precondition must be true or false"),
            (_is_num(self.damping) and self.damping >= 0, f"damping must be non-negative, got {_show(self.damping)}"),
            (
                self.trust_radius is None or (_is_num(self.trust_radius) and self.trust_radius > 0),
                f"trust_radius must be a positive number of radians per knot or null, got {_show(self.trust_radius)}",
            ),
            (self.start_gradient in ("none", "exact"), f"start_gradient must be none or exact, got {_show(self.start_gradient)}"),
            (_is_int(self.workers) and self.workers >= 0, f"workers must be a non-negative integer, got {_show(self.workers)}"),
            (hasattr(torch.optim, str(self.optimizer)), f"optimizer must name a torch.optim class, got {_show(self.optimizer)}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: The seeds torch takes (``torch.manual_seed``): a 64-bit integer, signed or not.
SEED_RANGE = (-(2**63), 2**64)
#: How deeply a config's values may nest (lists and mappings in task_options, say).
MAX_DEPTH = 32


def _show(value: Any, limit: int = 80) -> str:
    """``repr(value)`` for a message, cut to ``limit`` characters (a 100 MB value is not echoed)."""
    if isinstance(value, str) and len(value) > 4 * limit:
        value = value[: 4 * limit]
    try:
        text = repr(value)
    except ValueError:  # an integer of more digits than Python prints
        text = f"<an integer of {value.bit_length()} bits>" if isinstance(value, int) else f"<a {type(value).__name__}>"
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


def _depth(value: Any) -> int:
    """How deeply lists and mappings nest in ``value`` (0 for a plain value), counted without recursion."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        item, level = stack.pop()
        children = item.values() if isinstance(item, Mapping) else item if isinstance(item, (list, tuple)) else None
        if children is None:
            continue
        deepest = max(deepest, level + 1)
        if deepest > MAX_DEPTH:
            return deepest
        stack.extend((child, level + 1) for child in children)
    return deepest


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _json_kind(value: Any) -> str:
    """What a JSON value is, in words ("a list", "null")."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)):
        return "a list"
    return f"a {type(value).__name__}"


def _check_mapping(data: Any) -> None:
    if not isinstance(data, Mapping):
        raise ConfigError(f"the config must be a JSON object of TrainConfig fields, not {_json_kind(data)}")
    if _depth(data) > MAX_DEPTH:
        raise ConfigError(f"the config nests lists and mappings more than {MAX_DEPTH} deep")


def resolve_config(data: Mapping[str, Any]) -> TrainConfig:
    """A config from a mapping, with the task's preferred settings (``Task.default_train``) under it."""
    _check_mapping(data)
    if "task" not in data:
        raise ConfigError("the config must name a task")
    options = data.get("task_options", {})
    if not isinstance(options, dict):
        raise ConfigError("task_options must be a mapping")
    task = load_task(data["task"], **options)
    # the task's options in full, defaults included, so that config.json records what was trained
    return TrainConfig.from_dict({**dict(task.default_train), **dict(data), "task_options": _plain(task.options)})


def _plain(options: Mapping[str, Any]) -> dict[str, Any]:
    """A JSON-compatible copy of task options (tuples become lists, as JSON would read them back)."""
    return json.loads(json.dumps(dict(options)))


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a JSON or TOML config file, which must hold an object (a table) of TrainConfig fields."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file not found: {path}")
    if path.is_dir():
        raise ConfigError(f"config file {path} is a directory")
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise ConfigError(f"cannot parse config file {path}: {exc}") from None
    if not text.strip():
        raise ConfigError(f"config file {path} is empty; it must hold a JSON object of TrainConfig fields")
    try:
        if path.suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"cannot parse config file {path}: {str(exc)[:300]}") from None
    except RecursionError:
        raise ConfigError(f"cannot parse config file {path}: it nests lists or objects too deeply") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a JSON object of TrainConfig fields, not {_json_kind(data)}")
    if _depth(data) > MAX_DEPTH:
        raise ConfigError(f"config file {path} nests lists and objects more than {MAX_DEPTH} deep")
    return data


def build_multipliers(layer: DynamicsLayer, config: TrainConfig) -> SharedMultipliers | None:
    """The shared multipliers of the layer's bounds (None without any)."""
    bounds = [t for t in layer.residuals if isinstance(t, Bound)]
    return SharedMultipliers(bounds, config.constraint_penalty, config.dual_rate) if bounds else None


def build_layer(task: Task, config: TrainConfig) -> DynamicsLayer:
    """The dynamics layer of a run: the task's residual terms (or the paper's three) and its task residuals."""
    terms = task.residuals()
    if terms is None and config.limits == "constraints":
        terms = [TorqueEffort(), *default_bounds(config.constraint_fraction)]
    elif terms is None:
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

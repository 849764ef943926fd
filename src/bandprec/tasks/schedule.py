"""A task's schedule: the weight of every loss term and the learning-rate factor of its parameter groups, per step.

One object holds what changes during a run, and its state is checkpointed (docs/plugins.md, "Schedules").
Steps are numbered one way everywhere: step ``n`` is the ``n``-th optimizer step, counted from 1. Before step
``n`` the trainer reads :meth:`Schedule.weights` and :meth:`Schedule.lr_factors` with ``n``; after it, it calls
:meth:`Schedule.update` with ``n`` and that step's batch means; the log's row ``n`` and a checkpoint taken
after step ``n`` (whose ``step`` is ``n``) hold the state after ``update(n, ...)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

__all__ = ["Schedule", "check_lr_factors"]


class Schedule:
    """Constant weights and learning-rate factors; subclass it to schedule them (docs/plugins.md, "Schedules").

    ``weights``: a non-negative weight for every term, dynamics and task. ``lr_factors``: parameter-group
    name (the ``"name"`` key of a group from ``Task.param_groups``) → factor on the trainer's scheduled
    learning rate; groups not named get 1. A subclass overrides :meth:`weights`, :meth:`lr_factors`,
    :meth:`update` and, for what it learns during a run, :meth:`state_dict` / :meth:`load_state_dict`
    (a subclass need not call ``__init__``: it then starts with no weights and no factors).
    """

    _weights: Mapping[str, float] = {}
    _lr_factors: Mapping[str, float] = {}

    def __init__(self, weights: Mapping[str, float], lr_factors: Mapping[str, float] | None = None) -> None:
        self._weights = {str(k): float(v) for k, v in weights.items()}
        self._lr_factors = {str(k): float(v) for k, v in (lr_factors or {}).items()}

    def weights(self, step: int) -> dict[str, float]:
        """The weight of every term for step ``step`` (counted from 1)."""
        return dict(self._weights)

    def lr_factors(self, step: int) -> dict[str, float]:
        """Group name → factor on the scheduled learning rate for step ``step``; unnamed groups: 1."""
        return dict(self._lr_factors)

    def update(self, step: int, terms: Mapping[str, float]) -> None:
        """After step ``step``: ``terms`` holds its batch means (``"total"``, each term, ``"w_<term>"``)."""

    def state_dict(self) -> dict[str, Any]:
        """The state to checkpoint (plain numbers, lists and dicts); a constant schedule has none."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` (on resume)."""


def check_lr_factors(factors: Mapping[str, float], names: set[str], task: str) -> None:
    """Refuse factors for groups that do not exist, or that are negative or not finite (a task's bug: ValueError)."""
    unknown = sorted(set(factors) - names)
    if unknown:
        raise ValueError(
            f"task {task!r}: its schedule gives learning-rate factors for {unknown}, which name no parameter group "
            f"(the groups' names: {sorted(names)})"
        )
    bad = {k: v for k, v in factors.items() if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0)}
    if bad:
        raise ValueError(f"task {task!r}: learning-rate factors must be finite and non-negative, got {bad}")

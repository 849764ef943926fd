"""Tasks: the plugin contract (:class:`Task`, :class:`Trajectory`), options, the registry, schedules, metrics.

Tasks are found through the entry-point group ``bandprec.tasks`` or registered by :func:`register_task`.
"""

from __future__ import annotations

from bandprec.tasks import metrics, schedule
from bandprec.tasks.options import Option, option_problems
from bandprec.tasks.registry import ENTRY_POINT_GROUP, UnknownTaskError, available_tasks, load_task, plugin_failed, register_task
from bandprec.tasks.schedule import Schedule
from bandprec.tasks.task import PAPER_DYNAMICS_WEIGHTS, Task, TaskFactory, Trajectory

__all__ = [
    "ENTRY_POINT_GROUP",
    "Option",
    "PAPER_DYNAMICS_WEIGHTS",
    "Schedule",
    "Task",
    "TaskFactory",
    "Trajectory",
    "UnknownTaskError",
    "available_tasks",
    "load_task",
    "metrics",
    "option_problems",
    "plugin_failed",
    "register_task",
    "schedule",
]

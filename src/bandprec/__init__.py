"""bandprec: learn robot trajectories directly from the model-based trajectory loss.

The robot dynamics block (:class:`DynamicsLayer`) returns the dynamic losses and a copy
of the trajectory; its backward multiplies the whole gradient by the inverse of the
banded Gauss–Newton matrix of the dynamic loss (Hasselbring, Frese, Röfer, Sec. 4).

Importing bandprec changes nothing outside it: no environment variable, no allocator setting. The
allocator tuning that makes a backward ≈ 1.5 × faster is the explicit call :func:`keep_freed_memory`
(the ``bandprec`` command makes it; docs/layer.md, "Memory").

The public names load on first use (PEP 562): ``import bandprec`` and ``import bandprec.cli`` import
neither torch nor Pinocchio, so the command starts at once and an interrupt while it loads is a clean
exit; the first name asked for loads them all, as one import of the whole API.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from bandprec._compat import install_aliases as _install_aliases

if TYPE_CHECKING:  # the names, for type checkers and readers; at run time they load on first use
    from bandprec._api import *  # noqa: F403

_install_aliases()
__version__ = "0.1.0"

__all__ = [
    "BandprecError",
    "Bound",
    "CheckpointError",
    "ConfigError",
    "ConvergenceWarning",
    "CorruptFileError",
    "DivergenceError",
    "DynamicsLayer",
    "FrameAxis",
    "FramePosition",
    "FrameVelocity",
    "Kinematics",
    "NotPositiveDefiniteError",
    "PositionBound",
    "Residual",
    "ResidualContext",
    "Robot",
    "RowScaled",
    "Schedule",
    "Solution",
    "StartGradient",
    "StepMemory",
    "Task",
    "TerminalBraking",
    "TorqueBound",
    "TorqueEffort",
    "TorqueLimit",
    "Trajectory",
    "TrustRegion",
    "VelocityBound",
    "VelocityLimit",
    "WriteError",
    "available_tasks",
    "band",
    "default_bounds",
    "default_residuals",
    "dynamics",
    "errors",
    "keep_freed_memory",
    "kernels",
    "layer",
    "linalg",
    "load_task",
    "memory",
    "metrics",
    "model",
    "register_task",
    "residuals",
    "robots",
    "schedule",
    "solve",
    "stencil",
    "tasks",
    "training",
    "workers",
]


def _load() -> None:
    """Import the whole public API (bandprec._api) into this namespace."""
    from bandprec import _api

    globals().update({name: getattr(_api, name) for name in __all__})


def __getattr__(name: str) -> Any:
    """A name not loaded yet: load the whole API (as an eager ``import bandprec`` would have), then look again."""
    if not globals().get("_loaded"):
        globals()["_loaded"] = True
        _load()
        if name in globals():
            return globals()[name]
    raise AttributeError(f"module 'bandprec' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

"""What an installation runs with (``bandprec info``, ``bandprec --version``): versions, the kernel path in use and
why, the threads, and the installed tasks and optional engines.

The optional engines are looked up in the installed metadata, not imported (Drake takes seconds to import).
"""

from __future__ import annotations

import importlib.metadata
import os
import platform

__all__ = ["ENGINES", "engines", "report", "version_line", "versions"]

#: The optional engines: distribution → what it is for, and where it comes from.
ENGINES: dict[str, str] = {
    "mujoco": "the physics check of catches (bandprec simulate, catch --plot/--html): pip install 'bandprec-catching[sim]'",
    "drake": "the second contact engine, hydroelastic (bandprec simulate --engine drake): "
             "pip install 'bandprec-catching[drake]'",
    "meshcat": "the 3-D HTML replays (bandprec show, catch --html): pip install 'bandprec[viz]'",
}


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def versions() -> dict[str, str]:
    """bandprec's version and those of Python, torch (with its build: CPU or CUDA), pinocchio, numpy and scipy."""
    import numpy
    import pinocchio
    import scipy
    import torch

    from bandprec import __version__

    cuda = torch.version.cuda
    return {
        "bandprec": __version__,
        "python": platform.python_version(),
        "torch": f"{torch.__version__} ({f'CUDA {cuda}' if cuda else 'CPU build'})",
        "pinocchio": pinocchio.__version__,
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
    }


def engines() -> dict[str, str | None]:
    """The optional engines' installed versions (None: not installed)."""
    return {name: _version(name) for name in ENGINES}


def version_line() -> str:
    """One line: bandprec's version, torch's, pinocchio's and the kernel path (``bandprec --version``)."""
    import pinocchio
    import torch

    from bandprec import __version__
    from bandprec._native import kernels

    return f"bandprec {__version__} (torch {torch.__version__}, pinocchio {pinocchio.__version__}, kernels: {kernels.path()[0]})"


def _task_sources() -> dict[str, str]:
    """Task name → the distribution (and version) that installs it, for the installed task plugins."""
    from bandprec.tasks.registry import ENTRY_POINT_GROUP

    out = {}
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(ep, "dist", None)
        out[ep.name] = f"{dist.name} {dist.version}" if dist is not None else ep.value
    return out


def report() -> str:
    """The whole of ``bandprec info``, one fact a line."""
    import torch

    from bandprec._native import kernels
    from bandprec.tasks.registry import available_tasks

    lines = [f"{name:10s} {value}" for name, value in versions().items()]
    path, why = kernels.path()
    lines.append(f"{'kernels':10s} {path}: {why}")
    env = os.environ.get("BANDPREC_THREADS")
    lines.append(f"{'threads':10s} {kernels.default_threads()} kernel threads "
                 f"({'BANDPREC_THREADS=' + env if env else 'the usable cores; BANDPREC_THREADS sets them'}), "
                 f"{torch.get_num_threads()} torch threads")
    tasks, sources = available_tasks(), _task_sources()
    if not tasks:
        lines.append(f"{'tasks':10s} none installed (pip install ./plugins/reaching ./plugins/catching from a clone)")
    for name, description in tasks.items():
        origin = sources.get(name, "registered in this process")
        lines.append(f"{'task':10s} {name} ({origin}): {description}")
    for name, version in engines().items():
        lines.append(f"{'engine':10s} {name} {version or 'not installed'}: {ENGINES[name]}")
    return "\n".join(lines)

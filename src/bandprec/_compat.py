"""The module names of bandprec 0.1's flat layout, kept importable for one release with a DeprecationWarning.

``import bandprec.band`` (say) still works and gives the very module object ``bandprec.linalg.band``. Only
these old names are answered; every other import is left to Python's own finders. docs/design.md has the map.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from types import ModuleType

__all__ = ["OLD_NAMES", "install_aliases"]

#: old module name → its home in the layout by concept
OLD_NAMES: dict[str, str] = {
    f"bandprec.{old}": f"bandprec.{new}"
    for old, new in {
        "robot": "model.robot", "robots": "model.robots", "dynamics": "model.dynamics", "kinematics": "model.kinematics",
        "stencil": "residuals.stencil", "task_terms": "residuals.frame_terms",
        "band": "linalg.band", "trust_region": "linalg.trust_region",
        "backward": "layer.backward", "secant": "layer.step_memory", "workers": "layer.workers",
        "kernels": "_native.kernels", "kinematics_kernels": "_native.kinematics_kernels", "memory": "_native.memory",
        "schedule": "tasks.schedule", "metrics": "tasks.metrics",
        "config": "training.config", "train": "training.train", "resume": "training.resume", "rundir": "training.rundir",
        "runlog": "training.runlog", "atomic": "training.atomic", "distributed": "training.distributed",
        "launch": "training.launch", "sweep": "training.sweep", "plots": "training.plots",
    }.items()
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Answers the old names of one package only: the new module, under both names."""

    def __init__(self, names: dict[str, str]) -> None:
        self.names = dict(names)
        self._specs: dict[str, importlib.machinery.ModuleSpec | None] = {}

    def find_spec(self, name: str, path: object = None, target: object = None) -> importlib.machinery.ModuleSpec | None:
        if name not in self.names:
            return None
        return importlib.util.spec_from_loader(name, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        new = self.names[spec.name]
        warnings.warn(f"{spec.name} is now {new}; the old name goes away in the next release", DeprecationWarning, stacklevel=4)
        module = importlib.import_module(new)
        self._specs[new] = module.__spec__
        return module

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to run; the import system set the old name's spec on the module: give it its own back."""
        module.__spec__ = self._specs[module.__name__]


def install_aliases(names: dict[str, str] = OLD_NAMES) -> None:
    """Let the old names ``names`` (old → new module) be imported; idempotent per mapping."""
    if not any(isinstance(f, _Alias) and f.names == names for f in sys.meta_path):
        sys.meta_path.append(_Alias(names))

"""The compiled kernels: batched dynamics, band Gauss–Newton and task kinematics on their own threads, the GIL released.

``bandprec._native._kernels`` (``src/bandprec/_native/csrc/``, built by ``pip install``) runs Pinocchio's own
``rnea`` and ``computeRNEADerivatives`` from the pin wheel's ``libpinocchio_default`` over a batch
of states (``dynamics.cpp``), the band assembly, solves and trust-region steps of
:mod:`bandprec.linalg.band` and :mod:`bandprec.linalg.trust_region` (``band.cpp``, SciPy's LAPACK) and the frame
kinematics of :mod:`bandprec._native.kinematics_kernels` (``kinematics.cpp``), ``threads`` threads over the
batch, writing into the caller's arrays. The modules that use it take the compiled path when it is
importable; ``BANDPREC_KERNELS=python`` forces their Python reference paths (one Pinocchio call per
state from Python, torch's products, LAPACK from Python), ``BANDPREC_KERNELS=compiled`` makes its
absence an error.

The robot's model crosses to C++ as arrays (joint types and axes, parents, placements,
inertias, armature, gravity) and is rebuilt there with Pinocchio's own ``addJoint``, so no C++
object passes between the two bindings. Each kernel is checked against the Python model on a
few random states when it is made (:func:`kernel`).
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
import importlib.util
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin  # loads libpinocchio_default, which the extension links (before it is imported)

from bandprec.model.robot import JOINT_TYPES, Robot

__all__ = [
    "CHECK_TOLERANCE", "COST", "JOINT_TYPES", "KernelError", "available", "compiled_band", "default_threads", "disagreement",
    "band_kernels", "kernel", "mode", "path", "threads", "usable_cores", "use_compiled", "why_unavailable",
]

#: What the Python path costs where the kernels are missing (docs/benchmarks.md: a catching training step
#: 87.9 ms against 48.7 ms compiled, a layer forward + backward 50.8 ms against 24.7 ms, on 2 cores).
COST = "the Python reference path runs instead, about 2 x slower per training step (docs/benchmarks.md)"
#: The file a build that could not compile the kernels leaves beside them, with the reason (setup.py).
NOT_BUILT_FILE = "_kernels_not_built.txt"


def _not_built_reason() -> str:
    """Why the build left the kernels out, as the build recorded it (setup.py), or the usual cause."""
    note = Path(__file__).with_name(NOT_BUILT_FILE)
    with contextlib.suppress(OSError, UnicodeDecodeError):
        text = note.read_text().strip()
        if text:
            return text.splitlines()[0]
    return "no record of the build: installed without a C++17 compiler, or from a copy of the sources"


def _built_against() -> str | None:
    """The pin version bandprec's installed metadata requires: the one its kernels were built against (setup.py)."""
    with contextlib.suppress(importlib.metadata.PackageNotFoundError):
        for requirement in importlib.metadata.requires("bandprec") or []:
            found = re.fullmatch(r"pin\s*==\s*([\w.]+)", requirement.split(";")[0].strip())
            if found:
                return found.group(1)
    return None


def _load() -> tuple[Any, str | None]:
    """The extension module and None, or None and the real reason it cannot be used."""
    if importlib.util.find_spec(f"{__package__}._kernels") is None:
        return None, f"bandprec._native._kernels is not built ({_not_built_reason()}); {COST}"
    try:
        module = importlib.import_module(f"{__package__}._kernels")
    except ImportError as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if "pinocchio" in text.lower() or "undefined symbol" in text:
            built = _built_against()
            against = f"Pinocchio {built}" if built else "another libpinocchio"
            return None, (f"bandprec._native._kernels does not load with the installed pinocchio {pin.__version__}: it was built "
                          f"against {against} (an ABI mismatch: {text}); reinstall bandprec to rebuild it; {COST}")
        return None, f"bandprec._native._kernels is built but cannot be loaded ({text}); {COST}"
    built = str(getattr(module, "PINOCCHIO_VERSION", "unknown"))
    if built != pin.__version__:
        return None, (f"bandprec._native._kernels was built against Pinocchio {built} but pinocchio {pin.__version__} is "
                      f"installed (an ABI mismatch); reinstall bandprec to rebuild it against the installed pin "
                      f"(pip install --force-reinstall --no-deps ., or pip install pin=={built}); {COST}")
    return module, None


_kernels, _IMPORT_ERROR = _load()

#: Agreement the kernel must reach with the Python model on its check states, relative to their scale.
CHECK_TOLERANCE = 1e-12


class KernelError(RuntimeError):
    """The compiled kernels were asked for (``BANDPREC_KERNELS=compiled``) but cannot be used."""


def mode() -> str:
    """``BANDPREC_KERNELS``: ``"auto"`` (default: compiled if importable), ``"python"`` or ``"compiled"``."""
    value = os.environ.get("BANDPREC_KERNELS", "auto").strip().lower() or "auto"
    if value not in ("auto", "python", "compiled"):
        raise ValueError(f"BANDPREC_KERNELS must be 'auto', 'python' or 'compiled', got {value!r}")
    return value


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS tells it), at least 1."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def default_threads() -> int:
    """Threads of the kernels (and of ``rneaInParallel`` on the Python path): ``BANDPREC_THREADS`` if set,
    else the number of usable cores (data-parallel ranks set ``BANDPREC_THREADS`` to their share)."""
    env = os.environ.get("BANDPREC_THREADS")
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"BANDPREC_THREADS must be a positive integer, got {env!r}") from None
        if n < 1:
            raise ValueError(f"BANDPREC_THREADS must be a positive integer, got {env!r}")
        return n
    return usable_cores()


def threads(value: int | None) -> int:
    """``value`` checked to be a positive integer, or :func:`default_threads` for None."""
    if value is None:
        return default_threads()
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise ValueError(f"threads must be a positive integer, got {value!r}")
    return int(value)


def available() -> bool:
    """Whether the compiled extension is importable and matches the installed Pinocchio."""
    return _kernels is not None


def why_unavailable() -> str | None:
    """Why the compiled extension cannot be used (None if it can)."""
    return _IMPORT_ERROR


def _model_arrays(model: pin.Model) -> dict[str, np.ndarray] | str:
    """The arrays the kernel rebuilds ``model`` from, or why it cannot (an unsupported joint, a mimic joint)."""
    n = model.njoints - 1
    out = {
        "parents": np.zeros(n), "types": np.zeros(n), "axes": np.zeros((n, 3)), "rotations": np.zeros((n, 3, 3)),
        "translations": np.zeros((n, 3)), "masses": np.zeros(n), "levers": np.zeros((n, 3)),
        "inertias": np.zeros((n, 3, 3)),
    }
    for j in range(1, model.njoints):
        joint = model.joints[j]
        shortname = str(joint.shortname())
        if shortname not in JOINT_TYPES:
            return f"joint {model.names[j]!r} has the type {shortname}, which the compiled kernels do not support"
        i = j - 1
        out["parents"][i] = model.parents[j]
        out["types"][i] = JOINT_TYPES[shortname].code
        if shortname.endswith("Unaligned"):
            out["axes"][i] = np.asarray(joint.extract().axis, dtype=np.float64).reshape(3)
        placement, inertia = model.jointPlacements[j], model.inertias[j]
        out["rotations"][i], out["translations"][i] = placement.rotation, placement.translation
        out["masses"][i], out["levers"][i], out["inertias"][i] = inertia.mass, inertia.lever, inertia.inertia
    gravity = model.gravity
    if np.any(np.asarray(gravity.angular) != 0.0):
        return "the model's gravity has an angular part"
    out["armature"] = np.array(model.armature, dtype=np.float64)
    out["gravity"] = np.array(gravity.linear, dtype=np.float64)
    return out


def _check(k: object, robot: Robot) -> str | None:
    """Compare ``k`` with Pinocchio's Python bindings on random states; the disagreement, if any."""
    rng = np.random.default_rng(0)
    d = robot.dof
    q, v, a = (rng.uniform(-2.0, 2.0, (4, d)) for _ in range(3))
    tau, der = np.empty((4, d)), np.empty((4, 3, d, d))
    k.rnea(q, v, a, tau, 1)
    k.rnea_derivatives(q, v, a, der, 1)
    model, data = robot.model, robot.model.createData()
    for i in range(4):
        want_tau = pin.rnea(model, data, q[i], v[i], a[i])
        want = np.stack([np.array(x) for x in pin.computeRNEADerivatives(model, data, q[i], v[i], a[i])])
        for got, ref in ((tau[i], want_tau), (der[i], want)):
            error = disagreement(got, ref)
            if error is not None:
                return f"the compiled kernel disagrees with Pinocchio's Python bindings by {error:.3g}"
    return None


def disagreement(got: np.ndarray, ref: np.ndarray) -> float | None:
    """The largest difference of a kernel's ``got`` from Pinocchio's ``ref`` where it exceeds
    :data:`CHECK_TOLERANCE` of their scale (NaN included), else None (the kernels' self-checks)."""
    error = float(np.max(np.abs(got - ref)))
    return None if error <= CHECK_TOLERANCE * max(1.0, float(np.max(np.abs(ref)))) else error


def kernel(robot: Robot) -> object | None:
    """The robot's compiled kernel (made once and checked, cached on the robot), or None where it cannot be used.

    With ``BANDPREC_KERNELS=python`` this is None; with ``compiled`` a kernel that cannot be made
    raises :class:`KernelError` saying why.
    """
    wanted = mode()
    if wanted == "python":
        return None
    cached = robot.__dict__.get("_kernel")
    if cached is None:
        if _kernels is None:
            cached = _IMPORT_ERROR
        else:
            arrays = _model_arrays(robot.model)
            if isinstance(arrays, str):
                cached = arrays
            else:
                made = _kernels.Kernel(**arrays)
                cached = _check(made, robot) or made
        robot._kernel = cached
    if isinstance(cached, str):
        if wanted == "compiled":
            raise KernelError(f"BANDPREC_KERNELS=compiled, but {cached}")
        return None
    return cached


def band_kernels() -> Any | None:
    """The compiled band kernels (assembly, solves, trust-region steps of :mod:`bandprec.linalg.band` and
    :mod:`bandprec.linalg.trust_region`), or None on the Python path (``BANDPREC_KERNELS=python``, or not built;
    with ``BANDPREC_KERNELS=compiled`` a missing extension raises :class:`KernelError`)."""
    wanted = mode()
    if wanted == "python":
        return None
    if _kernels is None and wanted == "compiled":
        raise KernelError(f"BANDPREC_KERNELS=compiled, but {_IMPORT_ERROR}")
    return _kernels


def compiled_band() -> bool:
    """Whether the band assembly, solves and trust-region steps take the compiled path now (:func:`band_kernels`)."""
    return band_kernels() is not None


def use_compiled(robot: Robot | None = None) -> bool:
    """Whether the compiled path is taken now: for ``robot``'s dynamics (its kernel made and checked, see
    :func:`kernel`), or, without a robot, whether the compiled kernels are in use at all (built, importable,
    matching the installed Pinocchio, and not turned off by ``BANDPREC_KERNELS=python``)."""
    if robot is None:
        return mode() != "python" and available()
    return kernel(robot) is not None


def path() -> tuple[str, str]:
    """The kernel path in use, ``"compiled"`` or ``"python"``, and why, in words (``bandprec info``)."""
    wanted = mode()
    if wanted == "python":
        return "python", "BANDPREC_KERNELS=python asks for the Python reference path"
    if _kernels is None:
        return "python", str(_IMPORT_ERROR)
    origin = getattr(_kernels, "__file__", "bandprec._native._kernels")
    return "compiled", f"{origin}, built against Pinocchio {_kernels.PINOCCHIO_VERSION} (BANDPREC_KERNELS={wanted})"

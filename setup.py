"""Build of the compiled kernels ``bandprec._native._kernels`` (the rest of the package is in pyproject.toml).

The extension links the pin wheel's own ``libpinocchio_default``: headers and libraries come from
the ``cmeel.prefix`` folders of the build environment (the packages ``libpinocchio``, ``cmeel-eigen``
and ``cmeel-boost`` of ``[build-system]``), and its run path points into the ``cmeel.prefix/lib`` of
the environment it is installed in. The build is optional: where it fails (no C++ compiler, say)
bandprec installs without it and runs its Python reference path (``bandprec._native.kernels.why_unavailable``).
"""

from __future__ import annotations

import os
import sys
import sysconfig
from pathlib import Path

from setuptools import Extension, setup


def _prefixes() -> list[Path]:
    """Every ``cmeel.prefix`` folder on the build's ``sys.path`` (the build environment first)."""
    seen, out = set(), []
    for entry in sys.path:
        prefix = Path(entry or ".") / "cmeel.prefix"
        if prefix.is_dir() and prefix.resolve() not in seen:
            seen.add(prefix.resolve())
            out.append(prefix)
    return out


def _find(relative: str) -> Path:
    for prefix in _prefixes():
        if (prefix / relative).exists():
            return prefix
    raise RuntimeError(
        f"bandprec._native._kernels: no cmeel.prefix on sys.path holds {relative} (see [build-system] in pyproject.toml)"
    )


def _run_paths() -> list[str]:
    """Where the installed extension finds libpinocchio_default: beside it, and in the target environment."""
    target = str(Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix" / "lib")
    return ["$ORIGIN/../../cmeel.prefix/lib", *([target] if "$" not in target else [])]


def _extension() -> Extension:
    import pybind11

    pinocchio = _find("include/pinocchio/config.hpp")
    eigen = _find("include/eigen3/Eigen/Core")
    lib = pinocchio / "lib"
    return Extension(
        "bandprec._native._kernels",
        sources=sorted(str(p) for p in Path("src/bandprec/_native/csrc").glob("*.cpp")),
        depends=sorted(str(p) for p in Path("src/bandprec/_native/csrc").glob("*.hpp")),
        include_dirs=[pybind11.get_include(), str(pinocchio / "include"), str(eigen / "include" / "eigen3")],
        library_dirs=[str(lib)],
        libraries=["pinocchio_default"],
        # the definitions libpinocchio_default's CMake targets give their users (its ABI); no -march=native:
        # another vector width than the library's changes Eigen's alignment, and freeing crashes
        define_macros=[
            ("PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION", None),
            ("BOOST_MPL_LIMIT_LIST_SIZE", "30"),
            ("BOOST_MPL_LIMIT_VECTOR_SIZE", "30"),
            ("BOOST_MPL_CFG_NO_PREPROCESSED_HEADERS", None),
            ("BOOST_FUSION_INVOKE_MAX_ARITY", "12"),
            ("NDEBUG", None),
        ],
        extra_compile_args=["-std=c++17", "-O3", "-g0", "-fvisibility=hidden", "-Wno-deprecated-declarations"],
        # installed: site-packages/bandprec/_native/_kernels*.so beside site-packages/cmeel.prefix/lib; in place (an
        # editable install) the target environment's (an isolated build keeps its sys.prefix); and in any case
        # bandprec._native.kernels imports pinocchio first, which has loaded the library already
        extra_link_args=[*(f"-Wl,-rpath,{path}" for path in _run_paths()), "-pthread"],
        language="c++",
        optional=os.environ.get("BANDPREC_REQUIRE_KERNELS") != "1",
    )


setup(ext_modules=[_extension()])

"""Build of the compiled kernels ``bandprec._native._kernels`` and the dependencies that follow from it (the rest of the
package is in pyproject.toml).

The extension links the pin wheel's own ``libpinocchio_default``: headers and libraries come from
the ``cmeel.prefix`` folders of the build environment (the packages ``libpinocchio``, ``cmeel-eigen``
and ``cmeel-boost``; ``tools/build_backend.py`` asks for the libpinocchio of the pin already installed),
and its run path points into the ``cmeel.prefix/lib`` of the environment it is installed in. So the
package requires exactly the pin it was compiled against (``pin==X``, the version in the headers).

The build is optional: where it fails (no C++ compiler, say) bandprec installs without it, prints one line
saying so and what it costs, and leaves the reason beside the package (``_kernels_not_built.txt``), which
``bandprec._native.kernels.why_unavailable`` and ``bandprec info`` report. ``BANDPREC_REQUIRE_KERNELS=1`` makes a
failed build an error. The C++ files compile in parallel (``BANDPREC_BUILD_JOBS``, default: the usable cores),
and the build's scratch folder lies outside the source tree (no ``build/`` left in a clone): a folder of the
system's temporary directory per source tree, which also keeps the last builds of the extension, so that a
reinstall of the same sources against the same Pinocchio copies it instead of compiling again.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import os
import re
import shutil
import sys
import sysconfig
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent
NOT_BUILT_FILE = "_kernels_not_built.txt"  # bandprec._native.kernels.NOT_BUILT_FILE
COST = "the Python reference path runs instead, about 2 x slower per training step (docs/benchmarks.md)"
SUPPORTED = ">=4.0,<5"  # the pin releases the code supports (tools/build_backend.py)
DEPENDENCIES = [
    "torch>=2.3",
    "coal>=3.0",
    "numpy>=1.26",
    "scipy>=1.14",
    "example-robot-data>=4.1",
    "tqdm>=4.60",
]


def _say(line: str) -> None:
    print(f"bandprec: {line}", file=sys.stderr, flush=True)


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


def _header_version(prefix: Path) -> str:
    """The Pinocchio version of the headers in ``prefix`` (what the extension is compiled against)."""
    text = (prefix / "include/pinocchio/config.hpp").read_text(errors="replace")
    found = re.search(r'#\s*define\s+PINOCCHIO_VERSION\s+"([^"]+)"', text)
    if found is None:
        raise RuntimeError(f"bandprec._native._kernels: no PINOCCHIO_VERSION in {prefix}/include/pinocchio/config.hpp")
    return found.group(1)


def _run_paths() -> list[str]:
    """Where the installed extension finds libpinocchio_default: beside it, and in the target environment."""
    target = str(Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix" / "lib")
    return ["$ORIGIN/../../cmeel.prefix/lib", *([target] if "$" not in target else [])]


def _jobs(requested: int | None) -> int:
    """Compile jobs: ``BANDPREC_BUILD_JOBS``, else ``build_ext --parallel N``, else the usable cores."""
    env = os.environ.get("BANDPREC_BUILD_JOBS", "").strip()
    if env:
        if not env.isdigit() or int(env) < 1:
            raise RuntimeError(f"BANDPREC_BUILD_JOBS must be a positive integer, got {env!r}")
        return int(env)
    if requested:
        return int(requested)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


class BuildKernels(build_ext):
    """build_ext that compiles the kernels' C++ files in parallel and turns a failed build into one loud line."""

    def build_extension(self, ext: Extension) -> None:
        target = Path(self.get_ext_fullpath(ext.name))
        note = target.with_name(NOT_BUILT_FILE)
        cached = BUILD_BASE / "kernels" / f"{_cache_key(ext)}{target.suffix}"
        if cached.is_file() and not self.force:  # a reinstall of the same sources (make test after make demo, say)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(cached, target)
            note.unlink(missing_ok=True)
            _say(f"kernels: reused the build of the same sources against Pinocchio {PINOCCHIO} ({cached})")
            return
        jobs = min(_jobs(self.parallel), len(ext.sources))
        self.parallel = None  # one extension: the parallelism is over its files (below), not over extensions
        _say(f"compiling the kernels against Pinocchio {PINOCCHIO} ({len(ext.sources)} C++ files, {jobs} at a time; "
             "about 2 min of compiler time)")
        start = time.monotonic()
        target.unlink(missing_ok=True)  # never an older build's (built perhaps against another Pinocchio): the cache above
        serial = self.compiler.compile
        self.compiler.compile = _parallel(self.compiler, serial, jobs)
        try:
            super().build_extension(ext)
        except Exception as exc:  # a compiler missing or failing: the package still installs, with its Python path
            if os.environ.get("BANDPREC_REQUIRE_KERNELS") == "1":
                raise
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            why = f"the build failed ({type(exc).__name__}: {reason}); a C++17 compiler is needed"
            note.parent.mkdir(parents=True, exist_ok=True)
            note.write_text(why + "\n")
            _say(f"WARNING: the compiled kernels were NOT built: {why}; {COST}")
            return
        finally:
            self.compiler.compile = serial
        note.unlink(missing_ok=True)
        cached.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(target, cached)
        _say(f"kernels built in {time.monotonic() - start:.0f} s")


def _cache_key(ext: Extension) -> str:
    """What the compiled extension depends on: its sources, the Pinocchio, Eigen and pybind11 it is compiled
    with, the Python, and the compile and link arguments (the run paths into the target environment among them)."""
    import pybind11

    digest = hashlib.sha256()
    for name in [*ext.sources, *ext.depends]:
        digest.update(name.encode() + b"\0" + (HERE / name).read_bytes())
    eigen = next((d.version for d in importlib.metadata.distributions(name="cmeel-eigen")), "")
    for part in (PINOCCHIO, eigen, pybind11.__version__, sys.version, *ext.extra_compile_args, *ext.extra_link_args):
        digest.update(str(part).encode() + b"\0")
    return digest.hexdigest()[:16]


def _parallel(compiler, serial, jobs: int):  # distutils' compiler objects are untyped
    """``compiler.compile`` with its files compiled ``jobs`` at a time (distutils compiles one after another)."""

    def compile(sources, output_dir=None, macros=None, include_dirs=None, debug=0, extra_preargs=None,
                extra_postargs=None, depends=None):
        if jobs <= 1 or len(sources) <= 1:
            return serial(sources, output_dir, macros, include_dirs, debug, extra_preargs, extra_postargs, depends)
        macros, objects, extra_postargs, pp_opts, build = compiler._setup_compile(
            output_dir, macros, include_dirs, sources, depends, extra_postargs)
        cc_args = compiler._get_cc_args(pp_opts, debug, extra_preargs)

        def one(obj: str) -> None:
            src, ext = build[obj]
            compiler._compile(obj, src, ext, cc_args, extra_postargs, pp_opts)

        with ThreadPoolExecutor(jobs) as pool:
            list(pool.map(one, objects))  # list(): the first failure is raised here
        return objects

    return compile


def _heaviest_first(source: str) -> tuple[int, str]:
    order = ("kinematics", "dynamics", "band")
    stem = Path(source).stem
    return (order.index(stem) if stem in order else len(order), stem)


def _extension() -> Extension:
    import pybind11

    pinocchio = _find("include/pinocchio/config.hpp")
    eigen = _find("include/eigen3/Eigen/Core")
    lib = pinocchio / "lib"
    return Extension(
        "bandprec._native._kernels",
        # the slowest first, so that the parallel compile ends soonest (measured: kinematics, dynamics, band, module)
        sources=sorted((str(p.relative_to(HERE)) for p in (HERE / "src/bandprec/_native/csrc").glob("*.cpp")),
                       key=_heaviest_first),
        depends=sorted(str(p.relative_to(HERE)) for p in (HERE / "src/bandprec/_native/csrc").glob("*.hpp")),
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
    )


def _pinocchio() -> str | None:
    """The Pinocchio the kernels are compiled against (its headers' version), or None where there are no headers:
    while pip asks for the build requirements (``egg_info``, before libpinocchio is installed), or in a build
    without isolation in an environment without libpinocchio (then bandprec installs without its kernels)."""
    try:
        return _header_version(_find("include/pinocchio/config.hpp"))
    except RuntimeError as exc:
        if "egg_info" not in sys.argv:
            _say(f"WARNING: the compiled kernels are NOT built: {exc}; {COST}")
        return None


#: The package then requires exactly that pin (its ABI), or any of the supported ones without kernels.
PINOCCHIO = _pinocchio()
# scratch space of the build outside the source tree, one folder per source tree
BUILD_BASE = Path(tempfile.gettempdir()) / f"bandprec-build-{hashlib.sha256(str(HERE).encode()).hexdigest()[:12]}"

setup(
    ext_modules=[_extension()] if PINOCCHIO else [],
    cmdclass={"build_ext": BuildKernels},
    install_requires=[*DEPENDENCIES, f"pin=={PINOCCHIO}" if PINOCCHIO else f"pin{SUPPORTED}"],
    options={"build": {"build_base": str(BUILD_BASE)}},
)

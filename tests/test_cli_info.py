"""bandprec info and --version, and the kernels' diagnosis: the real reason they are not in use, never a silent fallback."""

from __future__ import annotations

import importlib
import importlib.util
import types

import pinocchio
import pytest
import torch

import bandprec
from bandprec import cli
from bandprec._native import kernels


def test_version(capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(["--version"])
    assert stop.value.code == 0
    line = capsys.readouterr().out.strip()
    assert line == (f"bandprec {bandprec.__version__} (torch {torch.__version__}, pinocchio {pinocchio.__version__}, "
                    f"kernels: {kernels.path()[0]})")


def test_info_names_versions_kernels_threads_tasks_and_engines(capsys, monkeypatch):
    monkeypatch.setenv("BANDPREC_THREADS", "3")
    assert cli.main(["info"]) == 0
    lines = capsys.readouterr().out.splitlines()
    fields = {line.split()[0] for line in lines}
    assert {"bandprec", "torch", "pinocchio", "numpy", "scipy", "kernels", "threads", "task", "engine"} <= fields
    assert f"pinocchio  {pinocchio.__version__}" in lines
    kernel_line = next(line for line in lines if line.startswith("kernels"))
    assert kernel_line.split()[1] == f"{kernels.path()[0]}:"
    assert any(line.startswith("threads    3 kernel threads (BANDPREC_THREADS=3)") for line in lines)
    assert any(line.startswith("task       reaching (bandprec-reaching") for line in lines)
    assert [line.split()[1] for line in lines if line.startswith("engine")] == ["mujoco", "drake", "meshcat"]


def test_info_tells_the_python_path_and_why(capsys, monkeypatch):
    monkeypatch.setenv("BANDPREC_KERNELS", "python")
    assert cli.main(["info"]) == 0
    assert "kernels    python: BANDPREC_KERNELS=python" in capsys.readouterr().out
    assert not kernels.use_compiled() and not kernels.compiled_band()


def test_the_queries_are_bools():
    assert isinstance(kernels.compiled_band(), bool) and isinstance(kernels.use_compiled(), bool)
    if kernels.mode() == "auto":
        assert kernels.compiled_band() == kernels.available() == kernels.use_compiled()
    assert (kernels.band_kernels() is not None) == kernels.compiled_band()


def test_not_built_is_said_so_with_the_build_s_reason(tmp_path, monkeypatch):
    """A build without a compiler leaves its reason beside the package; why_unavailable names it, not an import error."""
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None)
    note = tmp_path / kernels.NOT_BUILT_FILE
    monkeypatch.setattr(kernels, "__file__", str(tmp_path / "kernels.py"))
    module, why = kernels._load()
    assert module is None and why.startswith("bandprec._native._kernels is not built (no record of the build")
    assert "circular" not in why and kernels.COST in why
    note.write_text("the build failed (CompileError: command 'c++' failed: No such file or directory); a C++17 ...\n")
    module, why = kernels._load()
    assert "is not built (the build failed (CompileError: command 'c++' failed" in why


def test_an_abi_mismatch_names_both_versions(monkeypatch):
    fake = types.ModuleType("bandprec._native._kernels")
    fake.PINOCCHIO_VERSION = "3.9.9"
    monkeypatch.setattr(importlib, "import_module", lambda name: fake)
    module, why = kernels._load()
    assert module is None
    assert f"built against Pinocchio 3.9.9 but pinocchio {pinocchio.__version__} is installed (an ABI mismatch)" in why


def test_a_library_that_does_not_load_is_an_abi_mismatch(monkeypatch):
    def fail(name):
        raise ImportError("_kernels.so: undefined symbol: _ZN9pinocchio4rneaE")

    monkeypatch.setattr(importlib, "import_module", fail)
    module, why = kernels._load()
    assert module is None and "does not load with the installed pinocchio" in why and "undefined symbol" in why
    assert "an ABI mismatch" in why


def test_train_warns_when_the_kernels_are_missing(monkeypatch, capsys):
    monkeypatch.setattr(kernels, "_kernels", None)
    monkeypatch.setattr(kernels, "_IMPORT_ERROR", "bandprec._native._kernels is not built (test)")
    assert cli.main(["train", "reaching", "--nproc", "0"]) == 2  # refused after the warning, before any work
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "bandprec: warning: bandprec._native._kernels is not built (test)"

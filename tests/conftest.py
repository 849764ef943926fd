"""Hypothesis profiles for the fault-injection suites (tests/test_fuzz_*.py), chosen by ``HYPOTHESIS_PROFILE``.

* ``ci`` (the default, ``make test``): a few examples per suite, so that the suites stay a part of
  every run of the tests; derandomized, so that a run of the tests (CI's included) draws the same data as the
  last one and a failure reproduces (hypothesis still draws and shrinks the data; ``make fuzz`` draws anew);
* ``fuzz`` (``make fuzz``): ten times as many, a few minutes in all.

Each fault suite scales its examples from ``settings.default.max_examples`` (tests/_fuzz.py). Every
other hypothesis test in this directory sets its own ``max_examples`` and ``deadline``, so that the
profile leaves them as they are.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from hypothesis import settings

settings.register_profile("ci", max_examples=4, stateful_step_count=4, deadline=None, print_blob=True, derandomize=True)
settings.register_profile("fuzz", max_examples=40, stateful_step_count=6, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_configure(config: pytest.Config) -> None:
    """The test process keeps freed memory as the ``bandprec`` command does (an explicit call, as a user's program
    makes it: importing bandprec no longer does; docs/layer.md, "Memory"): its backwards run ≈ 1.5 × faster."""
    from bandprec._native.memory import keep_freed_memory  # noqa: PLC0415 (light: no torch)

    keep_freed_memory()


@pytest.fixture(scope="module", params=["compiled", "python"])
def kernel_path(request: pytest.FixtureRequest) -> Iterator[str]:
    """Every test of a module that uses it (``pytestmark = pytest.mark.usefixtures("kernel_path")``) runs on
    both paths of bandprec._native.kernels: the compiled kernels and the Python reference (``BANDPREC_KERNELS``)."""
    from bandprec._native import kernels  # noqa: PLC0415 (after the hypothesis profile is loaded)

    if request.param == "compiled" and not kernels.available():
        pytest.skip(f"no compiled kernels: {kernels.why_unavailable()}")
    before = os.environ.get("BANDPREC_KERNELS")
    os.environ["BANDPREC_KERNELS"] = request.param
    try:
        yield request.param
    finally:
        if before is None:
            os.environ.pop("BANDPREC_KERNELS", None)
        else:
            os.environ["BANDPREC_KERNELS"] = before

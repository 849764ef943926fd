"""Shared by the fault-injection suites (tests/test_fuzz_*.py): example counts from the hypothesis profile
(tests/conftest.py), and the one rule of what a failed load may raise."""

from __future__ import annotations

import contextlib
import io
import warnings

from hypothesis import settings

from bandprec.cli import main
from bandprec.errors import BandprecError


def examples(factor: int) -> int:
    """``factor`` times the profile's ``max_examples`` (ci: 4, fuzz: 40): a cheap suite takes more examples."""
    return factor * settings.default.max_examples


def assert_clear_error(exc: BaseException, *names: str) -> None:
    """``exc`` is one of bandprec's errors, or a ValueError whose message names one of ``names`` (a file, an argument);
    never a bare UnpicklingError, RuntimeError, KeyError, TypeError, IndexError, …"""
    message = str(exc).strip()
    assert message, f"{type(exc).__name__} without a message"
    if isinstance(exc, BandprecError):
        return
    assert isinstance(exc, ValueError) and any(n in message for n in names), (
        f"not a clear error: {type(exc).__name__}: {message[:300]}"
    )


def run_here(args: list[str], exits: bool = False) -> tuple[int, str, str]:
    """``bandprec ARGS`` in this process: exit code, stdout, stderr. With ``exits``, argparse's own exits (``--help``,
    a usage error: SystemExit) give their code as the process would end with it; without, they propagate."""
    out, err = io.StringIO(), io.StringIO()
    formatwarning = warnings.formatwarning  # main() replaces it
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(args)
            except SystemExit as exc:
                if not exits:
                    raise
                code = exc.code
    finally:
        warnings.formatwarning = formatwarning
    return code, out.getvalue(), err.getvalue()

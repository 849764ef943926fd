"""How the ``bandprec`` command reports what went wrong: one line per error, expected or internal.

An expected error (a :class:`bandprec.errors.BandprecError`, ``OSError``, ``FloatingPointError``, ``ImportError``, or a
``ValueError`` raised in bandprec's or a plugin's own code) is one line ``bandprec: error: …`` with exit code 2;
anything else is an internal error (exit code 1). :mod:`bandprec.errors` states the rule in full.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import os
import sys

from bandprec.errors import BandprecError, ConfigError, cut_message

__all__ = ["COMMANDS_GROUP", "TASKS_GROUP", "one_line_warning", "rank_exit", "report"]

COMMANDS_GROUP = "bandprec.commands"
TASKS_GROUP = "bandprec.tasks"


def one_line_warning(message: Warning | str, category: type[Warning], *args: object, **kwargs: object) -> str:
    return f"bandprec: warning: {message}\n"


def _own_packages() -> set[str]:
    """The top-level packages whose code is bandprec's or a plugin's (installed or registered)."""
    from bandprec.tasks import registry

    own = {"bandprec", "__main__"}
    for group in (TASKS_GROUP, COMMANDS_GROUP):
        for ep in importlib.metadata.entry_points(group=group):
            own.add(ep.value.split(":", 1)[0].split(".", 1)[0])
    for factory in registry._registry.values():
        module = getattr(factory, "__module__", None)
        if isinstance(module, str):
            own.add(module.split(".", 1)[0])
    return own


def _raised_in_own_code(exc: BaseException) -> bool:
    """Whether the last frame of ``exc``'s traceback lies in bandprec's or a plugin's code."""
    tb = exc.__traceback__
    if tb is None:
        return True
    while tb.tb_next is not None:
        tb = tb.tb_next
    top = str(tb.tb_frame.f_globals.get("__name__", "")).split(".", 1)[0]
    return top.startswith("bandprec_") or top in _own_packages()


def _expected(exc: BaseException) -> bool:
    """Whether ``exc`` reports a problem the user can fix (one line), not a bug (see :mod:`bandprec.errors`)."""
    if isinstance(exc, (BandprecError, OSError, FloatingPointError, ImportError)):
        return True
    return isinstance(exc, ValueError) and _raised_in_own_code(exc)


def rank_exit(code: int) -> int:
    """A rank of several ends at once (files are closed, its process group destroyed): the interpreter's teardown
    can abort on the threads of torch.distributed still joinable (``terminate called without an active exception``),
    which the launcher would take for a failed rank. Elsewhere: ``code``."""
    from bandprec.training.distributed import joined

    if not joined():
        return code
    with contextlib.suppress(Exception):
        sys.stdout.flush()
        sys.stderr.flush()
    os._exit(code)

def report(exc: Exception) -> int:
    """Print ``exc`` as the command's error (one line; a config error one line per problem); the exit code.

    A rank of a launched run hands its line to the launcher, which prints the failed run's one line; under torchrun
    each failing rank prints its own, naming itself; a rank that ended because another failed prints nothing."""
    from bandprec.training.distributed import PeerFailure, rank_environment
    from bandprec.training.launch import PEER_EXIT, report_rank_error

    env = rank_environment()
    if isinstance(exc, PeerFailure) and env is not None:
        return PEER_EXIT
    expected = _expected(exc)
    kind = "error" if expected else f"internal error ({type(exc).__name__}; rerun with --traceback)"
    lines = str(exc).strip().splitlines() or [type(exc).__name__]
    # a config error lists one problem per line (task options, say): all of them; anything else: its first line
    lines = lines if isinstance(exc, ConfigError) else lines[:1]
    if env is not None and env["WORLD_SIZE"] > 1 and not report_rank_error(kind, "; ".join(lines)):
        lines = [f"rank {env['RANK']}: {line}" for line in lines]
    elif env is not None and env["WORLD_SIZE"] > 1:
        lines = []
    for line in lines:
        print(f"bandprec: {kind}: {cut_message(line)}", file=sys.stderr)
    return 2 if expected else 1

"""The errors bandprec raises for what a user can act on: a bad config, a corrupt or foreign file, a diverged run,
a failed write.

Every class derives from :class:`BandprecError`, and also from the built-in exception that
code written before this module caught (``ValueError``, ``FloatingPointError``, ``OSError``),
so that ``except ValueError`` still catches a bad config.

How the ``bandprec`` command reports an exception (``bandprec.cli.main``):

* one line ``bandprec: error: …``, exit code 2, for the *expected* errors: every
  :class:`BandprecError`, ``OSError``, ``FloatingPointError``, ``ImportError``, and a
  ``ValueError`` raised in code of bandprec itself or of a task or command plugin (the
  last frame of its traceback lies in the package ``bandprec``, a ``bandprec_*`` package,
  a package that installs ``bandprec.tasks``/``bandprec.commands`` entry points, the module
  of a registered task's factory, or ``__main__``): there a ``ValueError`` is how a check
  of the user's input fails;
* ``bandprec: internal error (TYPE; rerun with --traceback): …``, exit code 1, for any
  other exception, including a ``ValueError`` raised inside a library frame (torch, NumPy,
  Pinocchio, the standard library): that is a bug of ours, not a mistake of the user's.
  A ``ValueError`` from a C function called directly by our code has no frame of its own and
  counts as ours.

Either way a line longer than :data:`MESSAGE_LIMIT` characters is cut (:func:`cut_message`).
"""

from __future__ import annotations

__all__ = [
    "BandprecError",
    "CheckpointError",
    "CommandError",
    "ConfigError",
    "ConvergenceWarning",
    "CorruptFileError",
    "DivergenceError",
    "WriteError",
    "cut_message",
]

#: The longest line of an error message the command prints (a 100 MB config value is not echoed).
MESSAGE_LIMIT = 2000


def cut_message(line: str, limit: int = MESSAGE_LIMIT) -> str:
    """``line``, cut to ``limit`` characters with a note of how long it was."""
    if len(line) <= limit:
        return line
    return f"{line[:limit]}… ({len(line)} characters, cut)"


class BandprecError(Exception):
    """An error the user can act on; the ``bandprec`` command reports it in one line."""


class ConfigError(BandprecError, ValueError):
    """A config, a config file or an argument is invalid."""


class ConvergenceWarning(UserWarning):
    """A solve ended before it converged (:attr:`bandprec.Solution.reason` says why, per instance)."""


class CommandError(BandprecError):
    """A command-line usage error, reported in one line with exit code 2."""


class CheckpointError(BandprecError, ValueError):
    """A checkpoint, model file or run directory is missing, corrupt or from another run."""


class CorruptFileError(CheckpointError):
    """A checkpoint or model file is damaged: unreadable, its checksum differs, or it holds non-finite values."""


class DivergenceError(BandprecError, FloatingPointError):
    """Training diverged; the run stopped with its last checkpoint from before the divergence."""


class WriteError(BandprecError, OSError):
    """Writing a file failed (a full disk, say); ``errno`` is the failed write's."""

    def __init__(self, message: str, errno: int | None = None) -> None:
        super().__init__(message)
        self.errno = errno  # type: ignore[misc]

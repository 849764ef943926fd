"""The lock of a run directory: one bandprec process at a time trains, resumes, evaluates or sweeps into it.

:class:`RunLock` holds ``fcntl.flock`` on the file ``.lock`` in the directory for as long as the process works in
it, and writes its pid and what it does into that file. A second process is refused at once with
:class:`RunDirBusy`, naming the directory and the holder's pid. The kernel releases the lock when its holder
dies (a SIGKILL included), so that a lock left behind never blocks: the next process takes it over and notes on
stderr that the last holder (its pid from the file) ended without releasing it. Where ``flock`` is missing (not POSIX) the
lock is a no-op.
"""

from __future__ import annotations

import contextlib
import errno
import os
import sys
from pathlib import Path
from types import TracebackType

from bandprec.errors import BandprecError
from bandprec.training.atomic import check_target

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK", "RunDirBusy", "RunLock"]

#: The lock file of a run directory (or a sweep directory).
LOCK = ".lock"


class RunDirBusy(BandprecError, OSError):
    """Another process holds the run directory's lock."""


def _alive(pid: int) -> bool:
    """Whether a process ``pid`` runs (one of another user's counts)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holder(text: str) -> tuple[int | None, str]:
    """The pid and the activity recorded in a lock file's ``text`` (``"1234 train"``)."""
    pid, _, what = text.strip().partition(" ")
    try:
        return int(pid), what.strip()
    except ValueError:
        return None, ""


class RunLock:
    """The lock of the directory ``path`` for ``what`` (``"train"``, ``"eval"``, ``"sweep"``), held between
    :meth:`acquire` and :meth:`release` (or as a context manager). Acquiring twice in one process is refused
    as it is for another process. ``note``: print the note on a lock taken over (:attr:`taken_over` holds it
    either way)."""

    def __init__(self, path: str | os.PathLike[str], what: str, *, note: bool = True) -> None:
        self.path = Path(path)
        self.file = self.path / LOCK
        self.what = what
        self.note = note
        #: the pid of the last holder, where it ended without releasing the lock
        self.taken_over: int | None = None
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock, or raise :class:`RunDirBusy` at once (never waits); notes on stderr where the last holder
        died without releasing it."""
        if self._fd is not None or fcntl is None:
            return
        check_target(self.file, "lock")
        try:
            fd = os.open(self.file, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0),
                         0o644)
        except OSError as exc:
            raise RunDirBusy(f"cannot lock {self.path}: {exc.strerror or exc} ({self.file})", exc.errno) from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise RunDirBusy(f"cannot lock {self.path}: {exc.strerror or exc}", exc.errno) from None
                raise RunDirBusy(self._busy_message(fd), errno.EBUSY) from None
            previous = os.pread(fd, 4096, 0).decode("utf-8", "replace")
            pid, what = _holder(previous)
            if pid is not None and pid != os.getpid():
                self.taken_over = pid
            if self.taken_over is not None and self.note:  # a note, not a warning: after a kill this is how it goes on
                print(f"bandprec: note: {self.path}: the last {what or 'bandprec'} process there (pid {pid}) ended "
                      "without releasing its lock (killed?); taking the lock over", file=sys.stderr, flush=True)
            record = f"{os.getpid()} {self.what}\n".encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, record, 0)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd

    def _busy_message(self, fd: int) -> str:
        pid, what = _holder(os.pread(fd, 4096, 0).decode("utf-8", "replace"))
        if pid is None:
            who = "another bandprec process"
        elif _alive(pid):
            who = f"another bandprec process (pid {pid}{', ' + what if what else ''})"
        else:  # the recorded holder is dead, a process it started (and that inherited the lock) is not
            who = f"a process started by pid {pid}, which no longer runs ({what or 'bandprec'}); end that process"
        return (f"{self.path} is in use by {who}: one bandprec process at a time may work in a run directory; "
                "wait for it to end or choose another --out")

    def release(self) -> None:
        """Release the lock (the file stays, emptied: removing it would let two processes lock two files)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        os.close(fd)  # closing the descriptor releases the flock

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.release()

    def __del__(self) -> None:
        if self._fd is not None and sys is not None:
            with contextlib.suppress(Exception):
                self.release()

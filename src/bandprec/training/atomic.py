"""Atomic file writes: a file is either whole or as it was, and a failed write names the file.

Only a regular file or a new path is ever written: a device, a FIFO, a socket, a directory or a symbolic link
where a file is expected is refused (:class:`~bandprec.errors.WriteError`) before anything is written. The
temporary file beside the target is created with ``O_CREAT | O_EXCL | O_NOFOLLOW``, so that a symbolic link
planted at its name is never followed (it is removed, as is a temporary left by a killed process).
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
from pathlib import Path
from typing import IO

from bandprec.errors import WriteError

__all__ = ["check_target", "open_regular", "write_atomic"]

_DISK_FULL = {getattr(errno, name) for name in ("ENOSPC", "EDQUOT", "EFBIG", "EIO") if hasattr(errno, name)}
#: What a failed write on a full disk advises unless the caller says otherwise.
RETRY = "free space and run the command again"
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


def _write_failed(path: Path, exc: OSError, retry: str) -> WriteError:
    reason = exc.strerror or str(exc) or type(exc).__name__
    message = f"writing {path} failed: {reason}"
    if exc.errno in _DISK_FULL:
        message += f"; the disk may be full: {retry}"
    return WriteError(message, exc.errno)


def _kind(mode: int) -> str | None:
    """What a file of ``mode`` is, in words, where it is no regular file (None for a regular one)."""
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "no regular file"


def check_target(path: str | os.PathLike[str], verb: str = "write") -> Path:
    """``path`` as a :class:`Path` if bandprec may write (``verb``) there: a new path or a regular file (not
    followed through a symbolic link); otherwise :class:`~bandprec.errors.WriteError` naming the path and what it is."""
    path = Path(path)
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return path
    except OSError as exc:
        raise WriteError(f"cannot {verb} {path}: {exc.strerror or exc}", exc.errno) from None
    kind = _kind(mode)
    if kind is not None:
        raise WriteError(
            f"refusing to {verb} {path}: it is {kind}, not a regular file (bandprec reads and writes only regular "
            "files or new paths)", errno.EEXIST
        )
    return path


def open_regular(path: str | os.PathLike[str], flags: int, mode: str, *, create: bool = False) -> IO:
    """``path`` opened without following a symbolic link (``O_NOFOLLOW``), only if it is a regular file (or,
    with ``create``, a new one): ``flags`` are ``os.open``'s (``O_APPEND``, ``O_TRUNC``, …), ``mode`` ``open``'s."""
    path = check_target(path, "open")
    access = os.O_RDONLY if mode.startswith("r") and "+" not in mode else os.O_WRONLY

    def opener(name: str, _flags: int) -> int:
        try:
            fd = os.open(name, access | flags | _NOFOLLOW | _CLOEXEC | (os.O_CREAT if create else 0), 0o666)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise WriteError(f"refusing to open {path}: it is a symbolic link, not a regular file", exc.errno) from None
            raise
        kind = _kind(os.fstat(fd).st_mode)
        if kind is not None:  # replaced since the check: still no device, no FIFO is read or written
            os.close(fd)
            raise WriteError(f"refusing to open {path}: it is {kind}, not a regular file", errno.EEXIST)
        return fd

    return open(path, mode, opener=opener, **({} if "b" in mode else {"newline": ""}))  # noqa: SIM115 - the caller's


def _create_temporary(tmp: Path) -> int:
    """A new temporary file at ``tmp``, never through a symbolic link: whatever non-directory is there (a
    temporary a killed process left, a planted link) is removed, then the file is created exclusively."""
    for _ in range(3):
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC, 0o666)
        except FileExistsError:
            if stat.S_ISDIR(os.lstat(tmp).st_mode):
                raise WriteError(f"refusing to write {tmp}: it is a directory (bandprec's temporary file)",
                                 errno.EISDIR) from None
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()  # unlink removes a link itself, never its target
    raise WriteError(f"cannot create the temporary file {tmp}: something keeps creating it", errno.EEXIST)


def write_atomic(path: str | os.PathLike[str], data: bytes | memoryview, *, retry: str = RETRY) -> None:
    """Write ``data`` to a temporary file beside ``path``, fsync, rename over ``path``; on any failure remove the
    temporary file and leave ``path`` as it was (an ``OSError`` becomes :class:`~bandprec.errors.WriteError`,
    whose message on a full disk ends with ``retry``). ``path`` must be a regular file or a new path
    (:func:`check_target`): a device, a directory or a symbolic link there is refused before anything is written."""
    path = check_target(path)
    tmp = path.with_name(f".{path.name}.tmp")
    created = False
    try:
        with open(tmp, "wb", opener=lambda name, _flags: _create_temporary(Path(name))) as fh:
            created = True
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        check_target(path)  # again just before the rename: nothing put there meanwhile is replaced
        os.replace(tmp, path)
    except BaseException as exc:
        if created:
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise _write_failed(path, exc, retry) from exc
        raise

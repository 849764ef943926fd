"""Atomic file writes: a file is either whole or as it was, and a failed write names the file."""

from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path

from bandprec.errors import WriteError

__all__ = ["write_atomic"]

_DISK_FULL = {getattr(errno, name) for name in ("ENOSPC", "EDQUOT", "EFBIG", "EIO") if hasattr(errno, name)}


def _write_failed(path: Path, exc: OSError) -> WriteError:
    reason = exc.strerror or str(exc) or type(exc).__name__
    message = f"writing {path} failed: {reason}"
    if exc.errno in _DISK_FULL:
        message += "; the disk may be full: free space and resume (--resume)"
    return WriteError(message, exc.errno)


def write_atomic(path: str | os.PathLike[str], data: bytes | memoryview) -> None:
    """Write ``data`` to a temporary file beside ``path``, fsync, rename over ``path``; on any failure remove the
    temporary file and leave ``path`` as it was (an ``OSError`` becomes :class:`~bandprec.errors.WriteError`)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise _write_failed(path, exc) from exc
        raise

"""Helper processes that take shares of the batch in the layer's backward.

On the Python reference path Pinocchio holds the GIL and has no batched
``computeRNEADerivatives``, so the backward of one process is bound to one core (the compiled
kernels of :mod:`bandprec._native.kernels` thread the derivatives themselves; the rest of the backward,
assembly and solves, still runs in one process). The preconditioned gradient of sample b depends on
sample b alone, so the batch splits cleanly: each helper process computes the backward
of a contiguous share of the samples (recomputing its torques), the calling process the
last share. The results equal the single-process ones bit for bit.

Faults. Every message carries a request number, and a reply must carry its request's.
A helper whose exchange did not complete (an interrupt such as Ctrl-C in the calling
process, an error while sending or receiving) is killed at once, never read from again,
and replaced by a fresh one on the next call. So is a helper that ended (killed, crashed):
the call that needed its reply raises :class:`WorkerError` naming the helper and its exit
code, the next one starts a new helper. A helper that sends no reply (or accepts no job)
within :data:`TIMEOUT` seconds (stopped, hung) is killed and replaced, and the call raises
:class:`WorkerError`. Helpers ignore SIGINT: a terminal's Ctrl-C, which reaches the whole
process group, interrupts the calling process only, which ends the helpers it was waiting for.
"""

from __future__ import annotations

import contextlib
import itertools
import numbers
import os
import pickle
import selectors
import subprocess
import sys
import time
import weakref
from pathlib import Path
from typing import Any

import numpy as np

from bandprec.errors import BandprecError
from bandprec.layer._worker import HEADER

__all__ = ["MAX_WORKERS", "TIMEOUT", "BatchWorkers", "WorkerError", "check_workers", "max_workers"]

#: Seconds a helper may take to accept a job and to answer one (its start included); ``None``: no limit.
#: Generous: a reply is a whole share of a batch (or, for other users of the pool, of a simulation).
#: Read at every exchange, so it can be changed at run time; ``BatchWorkers(timeout=...)`` overrides it.
TIMEOUT: float | None = 3600.0
#: The most helper processes a pool may have, unless the machine has more CPUs (:func:`max_workers`).
MAX_WORKERS = 64

_HEADER = HEADER  # the helper's own framing (bandprec.layer._worker): request number, message length
_CHUNK = 1 << 20


class WorkerError(BandprecError, RuntimeError):
    """A helper process failed, ended or did not answer in time."""


class _Ended(Exception):
    """The helper's end of a pipe closed (internal)."""


def max_workers() -> int:
    """The largest allowed number of helpers: :data:`MAX_WORKERS`, or the CPU count if larger."""
    return max(MAX_WORKERS, os.cpu_count() or 1)


def check_workers(workers: Any, minimum: int = 0) -> int:
    """``workers`` as an int, checked to be an integer in [``minimum``, :func:`max_workers`]; else ValueError."""
    limit = max_workers()
    ok = (
        not isinstance(workers, bool)
        and isinstance(workers, numbers.Real)
        and minimum <= workers <= limit
        and float(workers).is_integer()
    )
    if not ok:
        kind = "non-negative" if minimum == 0 else "positive"
        raise ValueError(
            f"workers must be a {kind} integer in [{minimum}, {limit}] (the larger of {MAX_WORKERS} and the number of CPUs), "
            f"got {workers!r}"
        )
    return int(workers)


class BatchWorkers:
    """``workers`` helper processes that run ``backward(spec, ...)`` on shares of a batch.

    ``spec`` is pickled once to every helper; it must be importable there (the helpers
    get this process's ``sys.path``). Helpers start on first use and end with
    :meth:`close`, garbage collection or the end of the program; one that ended or failed
    is replaced on the next call (module docstring). ``timeout``: seconds per exchange
    (default: :data:`TIMEOUT`, read at each exchange).
    """

    def __init__(self, spec: Any, workers: int = 1, *, timeout: float | None = None) -> None:
        self.workers = check_workers(workers, minimum=1)
        if timeout is not None and not (isinstance(timeout, numbers.Real) and timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds or None, got {timeout!r}")
        self.timeout = timeout
        self._spec = spec
        self._procs: list[subprocess.Popen | None] = []
        self._pending: list[int | None] = []  # the request each helper owes a reply to
        self._deadline: list[float | None] = []
        self._requests = itertools.count(1)
        self._pickled: bytes | None = None
        self._finalizer: weakref.finalize | None = None

    def __getstate__(self) -> dict:
        return {"workers": self.workers, "_spec": self._spec, "timeout": self.timeout}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["_spec"], state["workers"], timeout=state.get("timeout"))

    # -- the pool's life -----------------------------------------------------------------------

    def _limit(self) -> float | None:
        return self.timeout if self.timeout is not None else TIMEOUT

    def _deadline_now(self) -> float | None:
        limit = self._limit()
        return None if limit is None else time.monotonic() + float(limit)

    def _start(self) -> None:
        """Start every helper (they import in parallel)."""
        try:
            self._pickled = pickle.dumps(self._spec, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, AttributeError, TypeError) as exc:
            raise WorkerError(f"the layer cannot be sent to a worker process ({exc}); use workers=0") from None
        self._procs[:] = [None] * self.workers
        self._pending[:] = [None] * self.workers
        self._deadline[:] = [None] * self.workers
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._pending)
        try:
            for share in range(self.workers):
                self._spawn(share)
            for share in range(self.workers):
                self._collect(share)
        except BaseException:
            self.close()
            raise

    def _spawn(self, share: int) -> None:
        """Start helper ``share`` and send it the spec (its reply is collected by :meth:`_collect`)."""
        script = Path(__file__).with_name("_worker.py")
        env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", BANDPREC_THREADS="1")
        proc = subprocess.Popen(
            [sys.executable, str(script)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, bufsize=0
        )
        if os.name == "posix":
            os.set_blocking(proc.stdin.fileno(), False)  # a full pipe must not block past the deadline
        self._procs[share] = proc
        try:
            self._exchange(share, ("init", list(sys.path), self._pickled))
        except _Ended:
            raise WorkerError(self._describe(share, proc, f"ended at its start (exit code {proc.returncode})")) from None

    def _ready(self, share: int) -> None:
        """Make helper ``share`` ready for a job: start the pool, or replace a helper that ended or owes a reply."""
        if not self._procs:
            self._start()
        proc = self._procs[share]
        if proc is None or proc.poll() is not None or self._pending[share] is not None:
            self._discard(share)
            self._spawn(share)
            self._collect(share)

    def _discard(self, share: int) -> None:
        """Kill helper ``share`` (if running) and forget it: whatever it was to reply is never read."""
        if share < len(self._procs) and self._procs[share] is not None:
            _kill(self._procs[share])
            self._procs[share] = None
            self._pending[share] = self._deadline[share] = None

    def cancel(self) -> None:
        """End the helpers whose replies are outstanding (after an interrupt); they are replaced on the next call."""
        for share, pending in enumerate(self._pending):
            if pending is not None:
                self._discard(share)

    def close(self) -> None:
        """End the helper processes (at once those still working); a later call starts new ones."""
        self.cancel()
        if self._finalizer is not None:
            self._finalizer()
        self._procs, self._pending, self._deadline, self._finalizer = [], [], [], None

    # -- jobs --------------------------------------------------------------------------------

    def shares(self, batch: int) -> list[slice]:
        """The contiguous shares of a batch: one per helper (possibly empty), the caller's last."""
        bounds = np.linspace(0, batch, self.workers + 2).astype(int)
        return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]

    def submit(self, share: int, *args: Any) -> None:
        """Start helper ``share`` on ``backward(spec, *args)``."""
        self._ready(share)
        try:
            self._exchange(share, ("run", args))
            return
        except _Ended:  # it ended while idle, before this job (e.g. killed): replace it and send again
            self._spawn(share)
            self._collect(share)
        proc = self._procs[share]
        try:
            self._exchange(share, ("run", args))
        except _Ended:
            raise WorkerError(self._describe(share, proc, f"ended (exit code {proc.returncode})")) from None

    def result(self, share: int) -> Any:
        """The return value of helper ``share``'s current job."""
        return self._collect(share)

    def _exchange(self, share: int, msg: tuple) -> None:
        """Send ``msg`` to helper ``share`` as a new request; on any failure the helper is killed."""
        data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)  # a job that does not pickle leaves the helper be
        proc, request = self._procs[share], next(self._requests)
        self._pending[share], self._deadline[share] = request, self._deadline_now()
        try:
            _send(proc, _HEADER.pack(request, len(data)) + data, self._deadline[share])
        except _Ended:
            self._discard(share)
            raise
        except TimeoutError:
            self._discard(share)
            raise WorkerError(self._describe(share, proc, f"did not accept a job within {self._limit():g} s")) from None
        except BaseException:  # interrupted part-way: the helper's input is out of step
            self._discard(share)
            raise

    def _collect(self, share: int) -> Any:
        """The reply to helper ``share``'s outstanding request; on any failure the helper is killed."""
        proc, request = self._procs[share], self._pending[share]
        if proc is None or request is None:
            raise WorkerError(f"bandprec worker helper {share} has no job to reply to")
        try:
            number, reply = _receive(proc, self._deadline[share])
        except _Ended:
            self._discard(share)
            raise WorkerError(self._describe(share, proc, f"ended (exit code {proc.returncode})")) from None
        except TimeoutError:
            self._discard(share)
            raise WorkerError(self._describe(share, proc, f"sent no reply within {self._limit():g} s")) from None
        except BaseException:
            self._discard(share)
            raise
        if number != request:  # cannot happen while every failed exchange kills its helper
            self._discard(share)
            raise WorkerError(self._describe(share, proc, f"replied to request {number} instead of {request}"))
        self._pending[share] = self._deadline[share] = None
        if reply[0] == "error":
            if len(reply) > 2 and isinstance(reply[2], (ValueError, ArithmeticError, np.linalg.LinAlgError)):
                raise reply[2]  # an error about the input: the same as in this process
            raise WorkerError(f"bandprec worker helper {share} failed: {reply[1]}")
        return reply[1]

    @staticmethod
    def _describe(share: int, proc: subprocess.Popen, what: str) -> str:
        return (f"bandprec worker helper {share} (pid {proc.pid}) {what}; it was ended and is replaced on the next "
                "call (or use workers=0)")


# -- the pipes ------------------------------------------------------------------------------------


def _wait(fileobj: Any, event: int, deadline: float | None) -> None:
    """Block until ``fileobj`` is ready for ``event`` or raise TimeoutError at ``deadline`` (POSIX only)."""
    if os.name != "posix":
        return
    with selectors.DefaultSelector() as sel:
        sel.register(fileobj, event)
        while True:
            left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            if sel.select(left):  # ready: even past the deadline (a reply that came while the caller worked)
                return
            if left == 0.0:
                raise TimeoutError


def _send(proc: subprocess.Popen, data: bytes, deadline: float | None) -> None:
    """Write ``data`` to the helper's input by ``deadline``; _Ended if the helper has gone."""
    fd, view = proc.stdin.fileno(), memoryview(data)
    while view:
        _wait(fd, selectors.EVENT_WRITE, deadline)
        try:
            view = view[os.write(fd, view[:_CHUNK]) :]
        except BlockingIOError:
            continue
        except OSError:  # BrokenPipeError: the helper ended
            raise _Ended from None


def _read(proc: subprocess.Popen, size: int, deadline: float | None) -> bytes:
    fd, parts, got = proc.stdout.fileno(), [], 0
    while got < size:
        _wait(fd, selectors.EVENT_READ, deadline)
        chunk = os.read(fd, min(size - got, _CHUNK))
        if not chunk:
            proc.wait()
            raise _Ended
        parts.append(chunk)
        got += len(chunk)
    return b"".join(parts)


def _receive(proc: subprocess.Popen, deadline: float | None) -> tuple[int, tuple]:
    """One reply (its request number, the unpickled reply) by ``deadline``; _Ended if the helper has gone."""
    number, size = _HEADER.unpack(_read(proc, _HEADER.size, deadline))
    return number, pickle.loads(_read(proc, size, deadline))


def _kill(proc: subprocess.Popen) -> None:
    with contextlib.suppress(OSError):
        proc.kill()  # SIGKILL ends a stopped process too
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)
    _close_pipes(proc)


def _close_pipes(proc: subprocess.Popen) -> None:
    for pipe in (proc.stdin, proc.stdout):
        if pipe is not None:
            with contextlib.suppress(OSError):
                pipe.close()


def _shutdown(procs: list[subprocess.Popen | None], pending: list[int | None]) -> None:
    """End the helpers: those owing a reply at once, the others at the end of their input."""
    for proc, owes in zip(procs, pending):
        if proc is not None and owes is not None:
            _kill(proc)
    idle = [proc for proc, owes in zip(procs, pending) if proc is not None and owes is None]
    for proc in idle:
        with contextlib.suppress(OSError):
            proc.stdin.close()  # a helper ends at the end of its input
    for proc in idle:
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            _kill(proc)
        _close_pipes(proc)

"""Helper processes that take shares of the batch in the layer's backward.

Pinocchio holds the GIL and has no batched ``computeRNEADerivatives``, so the backward of
one process is bound to one core. The preconditioned gradient of sample b depends on
sample b alone, so the batch splits cleanly: each helper process computes the backward
of a contiguous share of the samples (recomputing its torques), the calling process the
last share. The results equal the single-process ones bit for bit.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import subprocess
import sys
import weakref
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["BatchWorkers", "WorkerError"]


class WorkerError(RuntimeError):
    """A helper process failed or ended."""


class BatchWorkers:
    """``workers`` helper processes that run ``backward(spec, ...)`` on shares of a batch.

    ``spec`` is pickled once to every helper; it must be importable there (the helpers
    get this process's ``sys.path``). Helpers start on first use and end with
    :meth:`close`, garbage collection or the end of the program.
    """

    def __init__(self, spec: Any, workers: int = 1) -> None:
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers!r}")
        self.workers = int(workers)
        self._spec = spec
        self._procs: list[subprocess.Popen] = []
        self._finalizer: weakref.finalize | None = None

    def __getstate__(self) -> dict:
        return {"workers": self.workers, "_spec": self._spec, "_procs": [], "_finalizer": None}

    def _start(self) -> None:
        script = Path(__file__).with_name("_worker.py")
        env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", BANDPREC_THREADS="1")
        try:
            spec = pickle.dumps(self._spec, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, AttributeError, TypeError) as exc:
            raise WorkerError(f"the layer cannot be sent to a worker process ({exc}); use workers=0") from None
        for _ in range(self.workers):
            proc = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
            self._procs.append(proc)
        self._finalizer = weakref.finalize(self, _shutdown, self._procs)
        for proc in self._procs:
            _send(proc, ("init", list(sys.path), spec))
        for proc in self._procs:
            _receive(proc)

    def shares(self, batch: int) -> list[slice]:
        """The contiguous shares of a batch: one per helper (possibly empty), the caller's last."""
        bounds = np.linspace(0, batch, self.workers + 2).astype(int)
        return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]

    def submit(self, share: int, *args: Any) -> None:
        """Start helper ``share`` on ``backward(spec, *args)``."""
        if not self._procs:
            self._start()
        _send(self._procs[share], ("run", args))

    def result(self, share: int) -> Any:
        """The return value of helper ``share``'s current job."""
        return _receive(self._procs[share])[1]

    def close(self) -> None:
        """End the helper processes."""
        if self._finalizer is not None:
            self._finalizer()
        self._procs, self._finalizer = [], None


def _send(proc: subprocess.Popen, msg: tuple) -> None:
    try:
        pickle.dump(msg, proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
        proc.stdin.flush()
    except (BrokenPipeError, OSError):
        raise WorkerError(f"a bandprec worker process ended (exit code {proc.poll()}); use workers=0") from None


def _receive(proc: subprocess.Popen) -> tuple:
    try:
        reply = pickle.load(proc.stdout)
    except EOFError:
        raise WorkerError(f"a bandprec worker process ended (exit code {proc.wait()}); use workers=0") from None
    if reply[0] == "error":
        if len(reply) > 2 and isinstance(reply[2], (ValueError, ArithmeticError, np.linalg.LinAlgError)):
            raise reply[2]  # an error about the input: the same as in this process
        raise WorkerError(f"a bandprec worker process failed: {reply[1]}")
    return reply


def _shutdown(procs: list[subprocess.Popen]) -> None:
    for proc in procs:
        with contextlib.suppress(OSError):
            proc.stdin.close()  # a helper ends at the end of its input
    for proc in procs:
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
        if proc.stdout is not None:
            proc.stdout.close()

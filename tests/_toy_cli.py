"""``python tests/_toy_cli.py ARGS``: the ``bandprec`` command with the toy task registered, and hooks that kill
it at a chosen moment, for the kill-and-resume suite (tests/test_fuzz_resume.py).

Hooks, from the environment (all optional):

* ``FAULT_READY=PATH``: create PATH once the imports are done, just before the command starts;
* ``FAULT_STEP_SLEEP=SECONDS``: sleep after every step, so that a kill from outside lands in the middle of a run;
* ``FAULT_KILL_STEP=S``: SIGKILL this process right after step S (its checkpoint due, its log row not yet written);
* ``FAULT_RANK_ERROR=R:S``: rank R (of ``--nproc``) raises a RuntimeError right after step S;
* ``FAULT_KILL_WRITE=N:CUT``: SIGKILL this process in the middle of its N-th write to a run file (a log row, a
  temporary checkpoint, model or config file): a part of the data reaches the file, as where a buffer was
  flushed in part, the rest never does; CUT is the part, a fraction (``0.25``) or a number of bytes (``b3``).

A SIGKILL is a hard kill: no ``finally``, no flush, no handler runs.
"""

from __future__ import annotations

import builtins
import os
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _toy import Toy, ToySchedule

import bandprec
from bandprec.cli import main
from bandprec.training import atomic, rundir, runlog

_FILE_MODULES = {atomic, rundir, runlog}  # the modules that open the run's files


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(60)  # pragma: no cover - the signal ends the process first


class _KillingFile:
    """A file whose designated write stops part-way and kills the process."""

    writes = 0

    def __init__(self, fh, at: int, cut: str) -> None:
        self._fh, self._at, self._cut = fh, at, cut

    def write(self, data):
        _KillingFile.writes += 1
        if _KillingFile.writes != self._at:
            return self._fh.write(data)
        part = int(self._cut[1:]) if self._cut.startswith("b") else int(len(data) * float(self._cut))
        self._fh.write(data[: min(part, len(data))])
        self._fh.flush()
        _die()

    def __getattr__(self, name):
        return getattr(self._fh, name)

    def __iter__(self):
        return iter(self._fh)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self._fh.close()


def _install_hooks() -> None:
    sleep = float(os.environ.get("FAULT_STEP_SLEEP", "0"))
    kill_step = int(os.environ.get("FAULT_KILL_STEP", "0"))
    rank, _, error_step = os.environ.get("FAULT_RANK_ERROR", "").partition(":")
    if sleep or kill_step or rank:
        update = ToySchedule.update

        def hooked(self, step, terms):
            update(self, step, terms)
            if step == kill_step:
                _die()
            if rank and os.environ.get("RANK") == rank and step == int(error_step):
                raise RuntimeError(f"injected failure at step {step}")
            time.sleep(sleep)

        ToySchedule.update = hooked
    spec = os.environ.get("FAULT_KILL_WRITE")
    if spec:
        at, cut = spec.split(":")

        def killing_open(path, mode="r", *args, **kwargs):
            fh = builtins.open(path, mode, *args, **kwargs)  # noqa: SIM115 - returned open, as open() does
            return _KillingFile(fh, int(at), cut) if any(c in mode for c in "wa") else fh

        for module in _FILE_MODULES:  # the modules that write the files of a run
            module.open = killing_open


if __name__ == "__main__":
    bandprec.register_task("toy", Toy)
    _install_hooks()
    ready = os.environ.get("FAULT_READY")
    if ready:
        Path(ready).touch()
    sys.exit(main())  # as the console script calls it: the process's command (a Ctrl-C at its exit: 130)

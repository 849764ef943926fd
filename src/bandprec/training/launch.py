"""``bandprec train TASK --nproc N``: N ranks on this machine through torch's elastic launcher (what torchrun runs).

The launcher starts N processes of the same command (``python -m bandprec …``, or the script this process was
started as), each a rank of one gloo process group (:mod:`bandprec.training.distributed`), and watches them. A rank that
fails writes its one-line error to the error file the launcher gives it and exits; the launcher then ends the
other ranks and prints that one line, naming the rank. Ctrl-C reaches every rank: each finishes the same step,
rank 0 checkpoints and prints how to continue (docs/training.md).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from typing import Any

__all__ = ["LAUNCHED", "PEER_EXIT", "launch", "launched", "rank_program", "report_rank_error"]

#: The environment variable that marks a rank started by :func:`launch` (its errors go to the launcher).
LAUNCHED = "BANDPREC_LAUNCHED"
#: The exit code of a rank that ended because another rank failed (it reports nothing itself).
PEER_EXIT = 3


def launched() -> bool:
    """Whether this process is a rank started by :func:`launch`."""
    return os.environ.get(LAUNCHED) == "1"


def rank_program(entry: Callable[..., object] | None = None) -> list[str]:
    """How to start this program again: ``-m bandprec``, or the script whose ``main`` is ``entry``
    (``bandprec.cli.main``, which passes itself: the launcher does not import the command line)."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if spec is None and entry is not None and getattr(main, "main", None) is entry and getattr(main, "__file__", None):
        return [os.path.abspath(main.__file__)]  # the console script, or a script that registers tasks first
    return ["-m", "bandprec"]


def report_rank_error(kind: str, message: str) -> bool:
    """In a launched rank: hand the error line to the launcher (its error file); False where there is none."""
    path = os.environ.get("TORCHELASTIC_ERROR_FILE")
    if not launched() or not path:
        return False
    try:
        with open(path, "w") as fh:
            json.dump({"message": message, "kind": kind, "timestamp": int(time.time()), "time": time.time()}, fh)
    except OSError:
        return False
    return True


def _quiet_elastic() -> None:
    """The elastic agent logs every start and stop; the command prints one line per outcome instead."""
    for name in list(logging.root.manager.loggerDict):
        if name.startswith("torch.distributed"):
            logging.getLogger(name).setLevel(logging.CRITICAL)


def launch(nproc: int, argv: Sequence[str], *, shutdown_timeout: int = 60, entry: Callable[..., object] | None = None) -> int:
    """Run ``argv`` (a ``bandprec`` command line) as ``nproc`` ranks on this machine; returns the exit code.

    The ranks rendezvous on a free local port (c10d, as ``torchrun --standalone``); none is restarted. Each
    gets ``OMP_NUM_THREADS=1`` unless it is set. ``shutdown_timeout``: seconds the ranks have to stop
    gracefully (finish the step, checkpoint) after Ctrl-C or another rank's failure, before they are killed.
    """
    from torch.distributed.elastic.multiprocessing import DefaultLogsSpecs, SignalException
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.launcher.api import LaunchConfig, launch_agent

    _quiet_elastic()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ[LAUNCHED] = "1"
    with tempfile.TemporaryDirectory(prefix="bandprec-ranks-") as logs:
        config = LaunchConfig(
            min_nodes=1, max_nodes=1, nproc_per_node=nproc, run_id=f"bandprec-{uuid.uuid4().hex[:12]}",
            rdzv_backend="c10d", rdzv_endpoint="localhost:0", max_restarts=0, monitor_interval=0.1,
            logs_specs=DefaultLogsSpecs(log_dir=logs), shutdown_timeout=shutdown_timeout,
        )
        try:
            launch_agent(config, sys.executable, [*rank_program(entry), *argv])
        except ChildFailedError as exc:
            return _report_failure(exc.failures)
        except SignalException as exc:  # Ctrl-C or SIGTERM: the ranks had their graceful stop
            return 130 if getattr(exc, "sigval", None) is not None and exc.sigval.name == "SIGINT" else 143
        finally:
            os.environ.pop(LAUNCHED, None)
    return 0


def _report_failure(failures: Mapping[int, Any]) -> int:
    """Print the one line of the failed run (the root cause: the earliest rank that reported an error)."""
    codes = {f.exitcode for f in failures.values()}
    if codes <= {130, PEER_EXIT}:
        return 130  # stopped by Ctrl-C: rank 0 printed how to continue
    reported = sorted(  # the ranks that reported an error (whatever their exit code: a rank may abort on its way out)
        (data.get("time", f.timestamp), rank, data)
        for rank, f in failures.items()
        if isinstance(data := f.error_file_data, dict) and "kind" in data
    )
    if reported:
        _, rank, data = reported[0]
        same = {d["message"] for _, _, d in reported} == {data["message"]} and len(reported) == len(failures) > 1
        where = "" if same else f"rank {rank}: "  # every rank failed alike (a divergence): no rank to name
        print(f"bandprec: {data['kind']}: {where}{data['message']}", file=sys.stderr)
        return 2 if data["kind"] == "error" else 1
    # the rank that went away (killed, crashed), not one that lost contact with it: their timestamps are whole
    # seconds, often the same, so that the earliest alone named rank 0 for a killed rank 1
    rank, failure = min(failures.items(), key=lambda item: (item[1].exitcode == PEER_EXIT, item[1].timestamp, item[0]))
    if failure.exitcode < 0:
        what = f"was killed by {failure.signal_name()}"
    elif failure.exitcode == PEER_EXIT:
        what = "lost contact with the other ranks"
    else:
        what = f"ended with exit code {failure.exitcode}"
    print(f"bandprec: error: rank {rank} (pid {failure.pid}) {what}; the run stopped (continue it with --resume)",
          file=sys.stderr)
    return 2

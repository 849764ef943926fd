"""The per-step training log of a run directory: ``log.csv`` (and TensorBoard, when installed).

The log is only ever appended to; on a resume the rows after the checkpoint are dropped
atomically (:class:`RunLog`).
"""

from __future__ import annotations

import csv
import io
import os
import warnings
from collections.abc import Mapping
from pathlib import Path

from bandprec.errors import CheckpointError
from bandprec.training.atomic import open_regular, write_atomic
from bandprec.training.rundir import RunDir

__all__ = ["RESUME_RETRY", "RunLog", "postfix", "read_log"]

#: What a failed write of a run's file on a full disk advises.
RESUME_RETRY = "free space and resume (--resume)"


def read_log(path: Path, keep_until: int) -> tuple[list[str] | None, list[dict[str, str]]]:
    """The columns of the log at ``path`` and its complete rows up to step ``keep_until``; a damaged log (a row
    without a step number, an unreadable file) raises :class:`~bandprec.errors.CheckpointError` naming it. Only
    complete lines count: a kill can leave the start of a row ("1" of step 15's, kept as step 1) or of the header."""
    try:
        with open_regular(path, 0, "r") as fh:
            text = fh.read()
        reader = csv.DictReader(io.StringIO(text[: text.rfind("\n") + 1], newline=""))
        columns = reader.fieldnames and list(reader.fieldnames)
        rows = []
        for number, row in enumerate(reader, start=2):
            step = row.get("step")
            if step is None or not step.strip().isdigit():
                raise ValueError(f"line {number} has no step number ({str(step)[:40]!r})")
            if int(step) <= keep_until:
                rows.append(row)
    except (ValueError, csv.Error, UnicodeDecodeError) as exc:
        raise CheckpointError(
            f"{path} is damaged ({str(exc)[:200]}): the run cannot be resumed with it; move it away to resume "
            "with a log that starts at the checkpoint"
        ) from None
    return columns or None, rows


class RunLog:
    """The per-step CSV log (and TensorBoard, when installed), only ever appended to.

    On a resume the rows after the checkpoint are dropped by writing the rows kept to a
    temporary file and renaming it over the log, so that a kill at any moment leaves either
    the old log or the new one, never a truncated one. Only complete lines count: the
    unterminated end that a kill can leave (a part of a row or of the header) is dropped too.
    """

    def __init__(self, path: Path, keep_until: int | None, tensorboard: bool) -> None:
        self.path = path
        self.columns: list[str] | None = None
        if keep_until is not None and not path.exists() and keep_until > 0:
            warnings.warn(f"{path} is missing (deleted?): the resumed run's log holds only the steps after "
                          f"{keep_until}", stacklevel=2)
        if keep_until is None or not path.exists():  # a new run: an empty log (never through a symbolic link)
            self.fh = open_regular(path, os.O_TRUNC | os.O_APPEND, "a", create=True)
        else:  # resume: drop steps after the checkpoint, atomically
            self.columns, rows = read_log(path, keep_until)
            kept = io.StringIO(newline="")
            if self.columns:
                writer = csv.DictWriter(kept, fieldnames=self.columns)
                writer.writeheader()
                writer.writerows(rows)
            write_atomic(path, kept.getvalue().encode(), retry=RESUME_RETRY)
            self.fh = open_regular(path, os.O_APPEND, "a")
        self.writer: csv.DictWriter | None = None
        if self.columns:
            self._start_writer(self.columns)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(RunDir(path.parent).tensorboard))
            except Exception:  # TensorBoard is optional
                self.tb = None

    def _start_writer(self, columns: list[str]) -> None:
        self.columns = columns
        self.writer = csv.DictWriter(self.fh, fieldnames=columns, extrasaction="ignore")
        if self.fh.tell() == 0:
            self.writer.writeheader()

    def write(self, row: dict[str, float]) -> None:
        if self.writer is None:
            self._start_writer(list(row))
        self.writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})  # type: ignore[union-attr]
        if self.tb is not None:
            for k, v in row.items():
                if k != "step":
                    self.tb.add_scalar(k, v, int(row["step"]))

    def flush(self) -> None:
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def close(self) -> None:
        self.fh.close()
        if self.tb is not None:
            self.tb.close()


def postfix(row: Mapping[str, float], units: Mapping[str, str]) -> str:
    """The unweighted loss terms with their units (the dynamics terms are dimensionless, eqs. 7, 9, 10)."""
    skip = {"step", "lr", "time"}
    return " ".join(
        f"{k}={v:.3g}" + (f" {units[k]}" if units.get(k) else "")
        for k, v in row.items() if k not in skip and not k.startswith(("w_", "x_", "step_", "lambda_"))
    )

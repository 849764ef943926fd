"""The per-step training log of a run directory: ``log.csv`` (and TensorBoard, when installed).

The log is only ever appended to; on a resume the rows after the checkpoint are dropped
atomically (:class:`RunLog`).
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

from bandprec.training.atomic import write_atomic
from bandprec.training.rundir import RunDir

__all__ = ["RunLog"]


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
        if keep_until is None or not path.exists():
            path.write_text("")  # a new run: an empty log
        else:  # resume: drop steps after the checkpoint, atomically
            with open(path, newline="") as fh:
                text = fh.read()
            # only complete lines: a kill can leave the start of a row ("1" of step 15's, kept as step 1) or of the header
            reader = csv.DictReader(io.StringIO(text[: text.rfind("\n") + 1], newline=""))
            self.columns = reader.fieldnames and list(reader.fieldnames)
            rows = [r for r in reader if int(r["step"]) <= keep_until]
            kept = io.StringIO(newline="")
            if self.columns:
                writer = csv.DictWriter(kept, fieldnames=self.columns)
                writer.writeheader()
                writer.writerows(rows)
            write_atomic(path, kept.getvalue().encode())
        self.fh = open(path, "a", newline="")  # noqa: SIM115 - open for the run, closed by close()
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

"""A run directory's files: their names (:class:`RunDir`), atomic checked saves, loading, and the per-step log.

A run directory holds ``config.json`` (the resolved :class:`~bandprec.training.config.TrainConfig` and the
``changes`` its resumes made), ``log.csv`` (one row per step), ``checkpoint.pt`` (the latest),
``model.pt`` (the final model), ``eval.json`` (written by ``bandprec eval``) and, with TensorBoard
installed, ``tensorboard/``. Every caller takes these names from :class:`RunDir`.

Checkpoints and model files are written by :func:`save_atomic` (temporary file, fsync, rename) with a
SHA-256 of their content (key ``sha256``); :func:`load_checkpoint` checks it, the CRC-32 of every record of
the file's zip archive (which ``torch.load`` does not) and the finiteness of every floating tensor.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from bandprec.errors import CheckpointError, CorruptFileError
from bandprec.tasks.registry import load_task
from bandprec.tasks.task import Task
from bandprec.training.atomic import RETRY, write_atomic
from bandprec.training.config import TrainConfig, _json_kind

__all__ = [
    "CHECKPOINT",
    "CHECKSUM",
    "CONFIG",
    "EVAL",
    "FINAL_MODEL",
    "FORMAT",
    "LOG",
    "RUN_FILES",
    "TENSORBOARD",
    "RunDir",
    "load_checkpoint",
    "load_run",
    "load_weights",
    "read_run_config",
    "save_atomic",
    "write_run_config",
]

CONFIG = "config.json"
LOG = "log.csv"
CHECKPOINT = "checkpoint.pt"
FINAL_MODEL = "model.pt"
EVAL = "eval.json"
TENSORBOARD = "tensorboard"
#: The files (and the folder) of a run directory that bandprec writes (``.lock`` aside: :mod:`bandprec.training.runlock`).
RUN_FILES = (CONFIG, LOG, CHECKPOINT, FINAL_MODEL, EVAL, TENSORBOARD)
#: The format version of checkpoints and model files (key ``format``).
FORMAT = 1
#: The key of a saved dict's checksum (SHA-256 over the rest of its content, see :func:`save_atomic`).
CHECKSUM = "sha256"


@dataclass(frozen=True)
class RunDir:
    """A run directory and the paths of its files: ``RunDir("runs/x").checkpoint`` is ``runs/x/checkpoint.pt``."""

    path: Path

    def __init__(self, path: str | os.PathLike[str]) -> None:
        object.__setattr__(self, "path", Path(path))

    def __fspath__(self) -> str:
        return os.fspath(self.path)

    @property
    def config(self) -> Path:
        """``config.json``: the run's config and the changes its resumes made."""
        return self.path / CONFIG

    @property
    def log(self) -> Path:
        """``log.csv``: one row per step."""
        return self.path / LOG

    @property
    def checkpoint(self) -> Path:
        """``checkpoint.pt``: the latest checkpoint."""
        return self.path / CHECKPOINT

    @property
    def model(self) -> Path:
        """``model.pt``: the final model, once all steps are done."""
        return self.path / FINAL_MODEL

    @property
    def eval(self) -> Path:
        """``eval.json``: the test-set metrics written by ``bandprec eval``."""
        return self.path / EVAL

    @property
    def tensorboard(self) -> Path:
        """``tensorboard/``: the TensorBoard event files (only with TensorBoard installed)."""
        return self.path / TENSORBOARD


def _checksum(data: Mapping[str, Any]) -> str:
    """SHA-256 over a saved dict's content, ``sha256`` left out: keys in their order, plain values by type and
    ``repr``, tensors by dtype, shape and bytes (``torch.save`` and ``torch.load`` keep the order of dicts)."""
    digest = hashlib.sha256()

    def put(tag: bytes, payload: bytes) -> None:
        digest.update(tag + len(payload).to_bytes(8, "little") + payload)

    def feed(obj: Any) -> None:
        if isinstance(obj, torch.Tensor):
            t = obj.detach().cpu().contiguous()
            put(b"T", f"{t.dtype}{tuple(t.shape)}".encode())
            put(b"B", t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(obj, Mapping):
            put(b"D", str(len(obj)).encode())
            for key, value in obj.items():
                feed(key)
                feed(value)
        elif isinstance(obj, (list, tuple)):
            put(b"L", str(len(obj)).encode())
            for value in obj:
                feed(value)
        else:
            put(b"V", f"{type(obj).__name__}:{obj!r}".encode())

    feed({k: v for k, v in data.items() if k != CHECKSUM})
    return digest.hexdigest()


def _first_non_finite(obj: Any, where: str = "") -> str | None:
    """The name (``model/net.0.weight``) of the first floating tensor in ``obj`` with a NaN or infinity."""
    if isinstance(obj, torch.Tensor):
        if (obj.is_floating_point() or obj.is_complex()) and not bool(torch.isfinite(obj).all()):
            return where or "the tensor"
        return None
    if isinstance(obj, Mapping):
        items: Any = obj.items()
    elif isinstance(obj, (list, tuple)):
        items = enumerate(obj)
    else:
        return None
    for key, value in items:
        found = _first_non_finite(value, f"{where}/{key}" if where else str(key))
        if found is not None:
            return found
    return None


def save_atomic(obj: Any, path: str | os.PathLike[str], *, retry: str = RETRY) -> None:
    """``torch.save`` atomically: serialise in memory, write a temporary file beside ``path``, fsync, rename.

    A dict gets its checksum (key ``sha256``, see :func:`load_checkpoint`). On any failure the
    temporary file is removed and ``path`` keeps its old content; a failed write (a full disk)
    raises :class:`~bandprec.errors.WriteError`, an ``OSError`` naming the file (on a full disk: ending with
    ``retry``). A device, a directory or a symbolic link at ``path`` is refused (:func:`~bandprec.training.atomic.write_atomic`).
    """
    path = Path(path)
    if isinstance(obj, Mapping):
        obj = {k: v for k, v in obj.items() if k != CHECKSUM}
        obj[CHECKSUM] = _checksum(obj)
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    write_atomic(path, buffer.getbuffer(), retry=retry)


def _load_failure(exc: Exception) -> str:
    """Why ``torch.load`` refused a file, without torch's advice to load it unsafely."""
    text = str(exc).strip()
    if isinstance(exc, pickle.UnpicklingError) and "WeightsUnpickler error:" in text:
        detail = text.split("WeightsUnpickler error:", 1)[1].strip().splitlines()[0]
        detail = detail.split(". Please", 1)[0].strip().rstrip(".")
        return f"{detail}; a bandprec file holds only tensors and plain data"
    first = text.splitlines()[0] if text else ""
    if not first or "weights_only" in first.lower() or "weights only" in first.lower():
        return type(exc).__name__
    return first


def _check_records(path: Path) -> None:
    """Check the records of a zip archive (torch's file format) against their CRC-32s, before ``torch.load`` reads
    them: it does not, so that a damaged byte in a file without a checksum (an older run's, the shipped catching
    model) would load as other weights, and a damaged pickle would reach the unpickler. A record with CRC 0 was
    saved without one (torch's ``compute_crc32 = False``) and is left to the checksum; a file that is no zip
    archive (torch's legacy format, or one too damaged to find its directory) is left to ``torch.load``."""
    name = None
    try:
        # inside the try: is_zipfile itself raises BadZipFile for a damaged ZIP64 locator (Python 3.11)
        if not zipfile.is_zipfile(path):
            return
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():  # torch.save stores its records: a compressed one could inflate to GBs
                if info.compress_type != zipfile.ZIP_STORED:
                    raise CorruptFileError(
                        f"{path} is not a readable bandprec checkpoint: its record {info.filename} is compressed "
                        f"(method {info.compress_type}), which torch.save never writes; the file is crafted or damaged"
                    )
            for info in archive.infolist():
                if info.CRC == 0:
                    continue
                name = info.filename
                with archive.open(info) as fh:  # reading to the end checks the CRC-32
                    while fh.read(1 << 20):
                        pass
    except CorruptFileError:
        raise
    except zipfile.BadZipFile as exc:
        if name is not None and "CRC-32" in str(exc):
            raise CorruptFileError(
                f"{path} is corrupted: checksum mismatch in its record {name} (CRC-32); it changed after it was "
                "written: use another copy, or resume from an earlier one"
            ) from None
        raise CorruptFileError(
            f"{path} is not a readable bandprec checkpoint: it is corrupted or not a bandprec file (a damaged zip "
            f"archive: {exc})"
        ) from None
    except Exception as exc:  # a damaged header: an unknown compression, a short read, …
        raise CorruptFileError(
            f"{path} is not a readable bandprec checkpoint: it is corrupted or not a bandprec file (a damaged zip "
            f"archive: {str(exc).strip() or type(exc).__name__})"
        ) from None


def _overlap(t: torch.Tensor) -> str | None:
    """Why a loaded tensor's layout is not that of a saved tensor (``None`` if it is): elements that share memory (a
    stride of 0, an expanded or crafted view, which the next copy or check of it would allocate in full).
    ``torch.load`` builds such a view without allocating it."""
    dims = sorted((stride, size) for size, stride in zip(t.shape, t.stride()) if size > 1)
    span = 1  # the elements a dense layout of the dimensions seen so far spans
    for stride, size in dims:
        if stride < span:
            return f"its elements overlap in memory (shape {tuple(t.shape)}, strides {tuple(t.stride())})"
        span = stride * size
    return None  # torch.load itself refuses a view beyond its storage: a dense one holds at most the stored bytes


def _check_layouts(obj: Any, path: Path, where: str = "") -> None:
    """Refuse a loaded file whose tensors are not dense and within their storage (:func:`_overlap`): every tensor
    then occupies at most the bytes stored for it in the file, so no later step allocates more than the file holds."""
    if isinstance(obj, torch.Tensor):
        problem = _overlap(obj)
        if problem is not None:
            raise CorruptFileError(
                f"{path} is not a readable bandprec checkpoint: its tensor '{where or 'the tensor'}' is not a dense "
                f"tensor: {problem}; the file is crafted or damaged"
            )
        return
    items: Any = obj.items() if isinstance(obj, Mapping) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    for key, value in items:
        _check_layouts(value, path, f"{where}/{key}" if where else str(key))


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a checkpoint or model file safely (``weights_only=True``) and check it.

    A file with a checksum (key ``sha256``, written by :func:`save_atomic`) must match it; every
    file, with or without one, must pass the CRC-32 checks of its zip records (stored, not compressed) and
    hold finite floating tensors, each dense (no stride-0 view that a check would expand). Otherwise, and for
    a file that is no bandprec file, :class:`~bandprec.errors.CheckpointError` (``CorruptFileError`` for a
    damaged or crafted one). The result
    is the saved dict without its checksum.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no such file: {path}")
    _check_records(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CorruptFileError(
            f"{path} is not a readable bandprec checkpoint: it is corrupted or not a bandprec file ({_load_failure(exc)})"
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a bandprec checkpoint of format {FORMAT}")
    _check_layouts(data, path)  # before the checksum and the finiteness check read (and copy) the tensors
    stored = data.pop(CHECKSUM, None)
    if stored is not None:
        actual = _checksum(data)
        if stored != actual:
            raise CorruptFileError(
                f"{path} is corrupted: checksum mismatch (stored {str(stored)[:16]}…, content {actual[:16]}…); "
                "it changed after it was written: use another copy, or resume from an earlier one"
            )
    bad = _first_non_finite(data)
    if bad is not None:
        raise CorruptFileError(
            f"{path} holds non-finite values (NaN or infinity) in the tensor '{bad}': "
            "saved from a diverged run, or damaged; use an earlier checkpoint or train again"
        )
    return data


_RunConfig = tuple[dict[str, Any], list[dict[str, Any]]]  # a run's saved config and its changes


def read_run_config(run_dir: str | os.PathLike[str]) -> _RunConfig:
    """A run's ``config.json``: its TrainConfig fields, and the changes its resumes made (``changes``)."""
    path = RunDir(run_dir).config
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{Path(run_dir)} is not a bandprec run directory (no {CONFIG})") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path} is not a valid run config: {exc}") from None
    except RecursionError:
        raise CheckpointError(f"{path} is not a valid run config: it is nested too deeply") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} is not a valid run config: it holds {_json_kind(data)}, not a JSON object")
    changes = data.pop("changes", [])
    if not isinstance(changes, list):
        raise CheckpointError(f"{path} is not a valid run config: its changes are no list")
    return data, changes


def write_run_config(
    run_dir: str | os.PathLike[str], config: TrainConfig, changes: list[dict[str, Any]], *, retry: str = RETRY
) -> None:
    """Write a run's ``config.json`` atomically: ``config``'s fields and, if any, the ``changes`` of its resumes."""
    data = config.to_dict()
    if changes:
        data["changes"] = changes
    write_atomic(RunDir(run_dir).config, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode(), retry=retry)


def load_run(run_dir: str | os.PathLike[str]) -> tuple[TrainConfig, Task, nn.Module]:
    """The config, task and trained model of a finished run (``model.pt``, else the checkpoint)."""
    run_dir = Path(run_dir)
    files = RunDir(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"no such run directory: {run_dir}")
    if not files.config.is_file():
        raise CheckpointError(f"{run_dir} is not a bandprec run directory (no {CONFIG})")
    data, _changes = read_run_config(run_dir)
    try:
        config = TrainConfig.from_dict(data)
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{files.config} is not a valid run config: {exc}") from None
    task = load_task(config.task, **config.task_options)
    path = files.model
    if not path.exists():
        path = files.checkpoint
    state = load_checkpoint(path)
    model = task.build_model()
    load_weights(model, state.get("model"), path, f"the model of task {config.task!r}")
    model.eval()
    return config, task, model


def load_weights(model: nn.Module, state: object, path: str | os.PathLike[str], what: str = "the model") -> None:
    """Load ``state`` into ``model`` after checking its tensors' names and shapes; a mismatch names them all."""
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path} holds no model weights (a mapping of tensors)")
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [
        f"{k} {tuple(state[k].shape)} (expected {tuple(v.shape)})"
        for k, v in expected.items() if k in state and state[k].shape != v.shape
    ]
    problems = [f"{label} {', '.join(keys)}" for label, keys in
                (("missing", missing), ("unexpected", unexpected), ("other shapes:", shapes)) if keys]
    if problems:
        raise CheckpointError(f"{path}: its weights do not fit {what}: {'; '.join(problems)}")
    model.load_state_dict(state)

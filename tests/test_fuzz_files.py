"""Damaged files (issue 15): flipped bytes, a truncation, garbage appended or a block overwritten, at positions
hypothesis chooses, in a real run's ``model.pt``, ``checkpoint.pt`` and ``config.json`` and in the shipped catching
model (a copy in a temporary directory; as shipped, without a checksum, and saved with one).

Loading the damaged file (``load_checkpoint``, ``load_run``, ``Catcher.load``, ``bandprec eval``) must either raise one
of bandprec's errors, ``CheckpointError`` naming the file for a checkpoint or model file, or load a result identical
to the original's: a byte that does not matter (inside a zip header's padding, a JSON space turned into a tab), or,
in the config, an edit to another valid config, which is then what loads (with the same model). Never an exception of
another type (a raw UnpicklingError, RuntimeError, KeyError, …), never other weights or NaN, and ``bandprec eval``
never exits 0 with another model: it exits 2 with a one-line error, or 0 with the original metrics.

Examples per test: 10 times the hypothesis profile's (tests/conftest.py; ``make fuzz`` for many more).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
import torch
from _fuzz import assert_clear_error, examples, run_here
from _toy import Toy
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.errors import CheckpointError, CorruptFileError
from bandprec.training import train as tr
from bandprec.training.config import TrainConfig
from bandprec.training.rundir import FORMAT, load_checkpoint, load_run, save_atomic

SETTINGS = settings(max_examples=examples(10), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(autouse=True)
def toy_registered():
    bandprec.register_task("toy", Toy)


@st.composite
def damage(draw: st.DrawFn, size: int) -> tuple:
    """Damage to a file of ``size`` bytes (see :func:`damaged`): 1–3 flipped bytes, a truncation, garbage appended,
    or a block overwritten; drawn as positions, so that a failure shows them rather than the file."""
    kind = draw(st.sampled_from(["flip", "flip", "truncate", "append", "overwrite"]))
    position = st.integers(0, size - 1)
    if kind == "flip":
        return kind, tuple(draw(st.lists(st.tuples(position, st.integers(1, 255)), min_size=1, max_size=3)))
    if kind == "truncate":
        return kind, draw(position)
    if kind == "append":
        return kind, draw(st.binary(min_size=1, max_size=64))
    return kind, draw(position), draw(st.binary(min_size=1, max_size=16))


def damaged(data: bytes, how: tuple) -> bytes:
    out = bytearray(data)
    if how[0] == "flip":
        for at, mask in how[1]:
            out[at] ^= mask
    elif how[0] == "truncate":
        del out[how[1]:]
    elif how[0] == "append":
        out += how[1]
    else:
        out[how[1]:how[1] + len(how[2])] = how[2]
    return bytes(out)


def same(a: object, b: object) -> bool:
    """Whether two loaded values are identical: tensors bit for bit (with dtype and shape), containers item by item."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape
                and torch.equal(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b




@pytest.fixture(scope="module")
def toy_run(tmp_path_factory) -> Path:
    """A finished run of the toy task: config.json, log.csv, checkpoint.pt, model.pt (checksummed), eval.json."""
    bandprec.register_task("toy", Toy)
    run = tmp_path_factory.mktemp("fuzz-files") / "run"
    tr.train(tr.resolve_config({"task": "toy", "steps": 4, "checkpoint_every": 2}), run, progress=False)
    code, _, err = run_here(["eval", str(run)])
    assert code == 0, err
    return run


# -- checkpoint and model files --------------------------------------------------------------------------------------


def _loaded_or_refused(load: Callable[[Path], Any], path: Path) -> Any:
    """``load(path)`` of a damaged file, or None where it was refused with a CheckpointError naming the file;
    any other exception fails the test."""
    try:
        return load(path)
    except CheckpointError as exc:
        assert str(path) in str(exc), exc
        event(f"refused: {type(exc).__name__}")
        return None
    except Exception as exc:
        raise AssertionError(f"{type(exc).__name__} instead of a CheckpointError: {exc}") from exc


@pytest.mark.parametrize("name", ["model.pt", "checkpoint.pt"])
def test_a_damaged_checkpoint_or_model_file_is_refused_or_loads_the_same(toy_run, tmp_path, name):
    original = (toy_run / name).read_bytes()
    expected = load_checkpoint(toy_run / name)
    path = tmp_path / name

    @SETTINGS
    @given(how=damage(len(original)))
    def check(how: tuple) -> None:
        path.write_bytes(damaged(original, how))
        loaded = _loaded_or_refused(load_checkpoint, path)
        if loaded is None:
            return
        assert same(loaded, expected), "a damaged file loaded with other content"
        event("loaded the same")

    check()


# -- a run directory: load_run and bandprec eval ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ["config.json", "model.pt", "checkpoint.pt"])
def test_a_run_with_a_damaged_file_is_refused_or_evaluates_the_same(toy_run, tmp_path, name):
    """``checkpoint.pt`` is read only without a ``model.pt`` (a run that was stopped): that copy has none."""
    run = tmp_path / "run"
    shutil.copytree(toy_run, run)
    if name == "checkpoint.pt":
        (run / "model.pt").unlink()
    config, _, model = load_run(run)
    weights = model.state_dict()
    metrics = json.loads((toy_run / "eval.json").read_text())
    original = (run / name).read_bytes()

    @SETTINGS
    @given(how=damage(len(original)))
    def check(how: tuple) -> None:
        data = damaged(original, how)
        (run / name).write_bytes(data)
        (run / "eval.json").unlink(missing_ok=True)
        try:
            loaded, _, loaded_model = load_run(run)
        except Exception as exc:
            assert_clear_error(exc, str(run / name))
            event(f"refused: {type(exc).__name__}")
            loaded = None
        if loaded is not None:
            assert same(loaded_model.state_dict(), weights), f"a damaged {name} loaded other weights"
            if name == "config.json":  # an edit to another valid config is what loads
                edited = json.loads(data.decode())
                edited.pop("changes", None)
                assert loaded == TrainConfig.from_dict(edited)
                event("loaded the same" if loaded == config else "loaded an edited config")
            else:
                assert loaded == config
        code, out, err = run_here(["eval", str(run)])
        if loaded is None:
            assert code == 2 and not (run / "eval.json").exists(), (code, out, err)
            lines = err.strip().splitlines()
            assert lines and all(line.startswith("bandprec: error: ") for line in lines), err
        else:
            assert code == 0, err
            assert json.loads((run / "eval.json").read_text()) == metrics

    check()


# -- the catching model ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def catching_files(tmp_path_factory) -> dict[str, Path]:
    """The shipped catching model, as shipped (no checksum) and saved with a checksum, each a copy."""
    planner = pytest.importorskip("bandprec_catching.plan.planner")
    shipped = Path(str(resources.files("bandprec_catching").joinpath(planner.SHIPPED_MODEL)))  # as Catcher.load finds it
    if not shipped.is_file():
        pytest.skip("this installation ships no catching model")
    folder = tmp_path_factory.mktemp("fuzz-catcher")
    shutil.copy(shipped, folder / "shipped.pt")
    save_atomic(load_checkpoint(shipped), folder / "checksummed.pt")
    return {"shipped": folder / "shipped.pt", "checksummed": folder / "checksummed.pt"}


@pytest.mark.parametrize("variant", ["shipped", "checksummed"])
def test_a_damaged_catching_model_is_refused_or_loads_the_same(catching_files, tmp_path, variant):
    from bandprec_catching.plan.planner import Catcher

    original = catching_files[variant].read_bytes()
    reference = Catcher.load(catching_files[variant])
    weights, options = reference.model.state_dict(), reference.task.options
    path = tmp_path / f"{variant}.pt"

    @settings(SETTINGS, max_examples=examples(5))
    @given(how=damage(len(original)))
    def check(how: tuple) -> None:
        path.write_bytes(damaged(original, how))
        catcher = _loaded_or_refused(Catcher.load, path)
        if catcher is None:
            return
        assert same(catcher.task.options, options), "a damaged model file loaded other task options"
        assert same(catcher.model.state_dict(), weights), "a damaged model file loaded other weights"

    check()


# -- what the suite found (issue 15) ---------------------------------------------------------------------------------


def test_a_damaged_record_of_a_file_without_a_checksum_is_refused(toy_run, tmp_path):
    """``torch.load`` does not check the CRC-32 of the zip records: a flipped weight byte in a file without a checksum
    (an older run's, the shipped catching model) loaded as other weights. ``load_checkpoint`` checks them first."""
    state = {k: v for k, v in torch.load(toy_run / "model.pt", weights_only=True).items() if k != "sha256"}
    path = tmp_path / "old.pt"
    torch.save(state, path)
    data = bytearray(path.read_bytes())
    data[data.find(state["model"]["q0"].numpy().tobytes())] ^= 1
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptFileError, match=r"old\.pt is corrupted: checksum mismatch in its record old/data/\d+ \(CRC-32\)"):
        load_checkpoint(path)


def test_files_without_crcs_or_in_torchs_legacy_format_still_load(toy_run, tmp_path):
    state = load_checkpoint(toy_run / "model.pt")
    torch.save(state, tmp_path / "legacy.pt", _use_new_zipfile_serialization=False)
    assert same(load_checkpoint(tmp_path / "legacy.pt"), state)
    serialization = getattr(getattr(torch.utils, "serialization", None), "config", None)
    if serialization is None:  # an older torch: always CRCs
        return
    serialization.save.compute_crc32 = False
    try:
        save_atomic(state, tmp_path / "no_crc.pt")
    finally:
        serialization.save.compute_crc32 = True
    assert same(load_checkpoint(tmp_path / "no_crc.pt"), state)


def test_a_damaged_zip64_locator_is_refused(tmp_path):
    """A flipped byte can make the ZIP64 end locator claim several disks; Python's own zipfile.is_zipfile
    then raises BadZipFile (found by the damage search above): a CheckpointError naming the file instead."""
    import struct

    path = tmp_path / "model.pt"
    torch.save({"format": FORMAT, "x": torch.ones(3)}, path)
    data = path.read_bytes()
    locator = struct.pack("<4sIQI", b"PK\x06\x07", 0, 0, 2)  # signature, disk, offset, disks = 2
    path.write_bytes(data[:-42] + locator + data[-22:])
    with pytest.raises(CheckpointError, match=str(path)):
        load_checkpoint(path)

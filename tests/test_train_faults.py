"""Trainer faults from the fault probe (issue 15): corrupt files, divergence and rollback, resume with changes,
a full disk, config files that are no JSON object."""

from __future__ import annotations

import builtins
import csv
import errno
import hashlib
import json
import math
from importlib import resources

import pytest
import torch
from _toy import Toy

import bandprec
from bandprec.training import atomic
from bandprec.training import train as tr


@pytest.fixture(autouse=True)
def toy_registered():
    bandprec.register_task("toy", Toy)


def _error(name):
    """A class of bandprec.errors, imported late: on the unfixed code each test fails at its fault, not at import."""
    import bandprec.errors

    return getattr(bandprec.errors, name)


def _config(**kw):
    return tr.resolve_config({"task": "toy", **kw})


def _log(run_dir):
    with open(run_dir / "log.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _flip_a_weight_byte(path):
    """Flip the lowest bit of q0[0]'s stored bytes, as a bad disk or copy would: the zip stays readable."""
    q0 = torch.load(path, weights_only=True)["model"]["q0"]
    data = bytearray(path.read_bytes())
    at = data.find(q0.numpy().tobytes())
    assert at >= 0 and data.find(q0.numpy().tobytes(), at + 1) == -1
    data[at] ^= 1
    path.write_bytes(bytes(data))


# --- item 4: corrupted weights ------------------------------------------------------------------------------------


def test_flipped_bytes_in_a_model_file_or_checkpoint_are_detected(tmp_path):
    run = tmp_path / "run"
    tr.train(_config(steps=2), run, progress=False)
    for name in ("model.pt", "checkpoint.pt"):
        _flip_a_weight_byte(run / name)
        with pytest.raises(tr.CheckpointError, match=rf"{name} is corrupted: checksum mismatch") as info:
            tr.load_checkpoint(run / name)
        assert isinstance(info.value, _error("CorruptFileError"))
    with pytest.raises(tr.CheckpointError, match="is corrupted: checksum mismatch"):
        tr.load_run(run)
    with pytest.raises(tr.CheckpointError, match="is corrupted: checksum mismatch"):
        tr.train(_config(steps=4), run, resume=True, progress=False)


def test_non_finite_weights_are_refused_naming_the_tensor(tmp_path):
    run = tmp_path / "run"
    tr.train(_config(steps=2), run, progress=False)
    state = torch.load(run / "model.pt", weights_only=True)
    state["model"]["net.0.weight"][1, 2] = float("nan")
    tr.save_atomic(state, tmp_path / "checksummed.pt")  # a valid checksum over a NaN weight
    old = {k: v for k, v in state.items() if k != "sha256"}
    torch.save(old, tmp_path / "old.pt")  # a file without a checksum, as older versions wrote
    for name in ("checksummed.pt", "old.pt"):
        with pytest.raises(tr.CheckpointError, match=r"non-finite values .*'model/net\.0\.weight'") as info:
            tr.load_checkpoint(tmp_path / name)
        assert isinstance(info.value, _error("CorruptFileError"))


def test_files_carry_a_checksum_and_files_without_one_still_load(tmp_path):
    run = tmp_path / "run"
    tr.train(_config(steps=2), run, progress=False)
    for name in ("model.pt", "checkpoint.pt"):
        raw = torch.load(run / name, weights_only=True)
        assert isinstance(raw.get("sha256"), str) and len(raw["sha256"]) == 64
    old = {k: v for k, v in torch.load(run / "model.pt", weights_only=True).items() if k != "sha256"}
    torch.save(old, tmp_path / "old.pt")
    assert tr.load_checkpoint(tmp_path / "old.pt")["step"] == 2
    try:  # the shipped catching model has no checksum; it loads as it is (and is not rewritten)
        shipped = resources.files("bandprec_catching").joinpath("model/catcher.pt")
    except ModuleNotFoundError:
        return
    if shipped.is_file():
        before = hashlib.sha256(shipped.read_bytes()).hexdigest()
        assert "sha256" not in torch.load(str(shipped), weights_only=True)
        assert tr.load_checkpoint(str(shipped))["format"] == 1
        assert hashlib.sha256(shipped.read_bytes()).hexdigest() == before


def test_a_corrupt_file_is_named_corrupt_without_torch_advice_to_load_unsafely(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("code ran",))

    torch.save({"format": 1, "payload": Evil()}, tmp_path / "evil.pt")
    (tmp_path / "garbage.pt").write_bytes(b"\x00" * 300)
    for name in ("evil.pt", "garbage.pt"):
        with pytest.raises(tr.CheckpointError) as info:
            tr.load_checkpoint(tmp_path / name)
        message = str(info.value)
        assert "corrupted or not a bandprec file" in message, message
        for advice in ("weights_only", "can still be loaded", "trust", "safe_globals"):
            assert advice not in message, message


# --- item 5: divergence, rollback, resume with a changed learning rate ------------------------------------------


@pytest.mark.parametrize("blow_up", [1e9, math.nan])
def test_a_blow_up_stops_the_run_at_the_last_checkpoint_from_before_it(tmp_path, monkeypatch, blow_up):
    """The loss of step 5 is computed on the weights after step 4: the step-4 checkpoint holds the blown-up state,
    so the run must stop with the step-2 checkpoint on disk; the error says how to resume with a lower lr."""
    on = {"blow": True}
    original = Toy.loss_terms

    def loss_terms(self, inputs, trajectory, q_out):
        terms = original(self, inputs, trajectory, q_out)
        if on["blow"] and self.blend >= 2.0:  # the state after step 4 is "bad"
            terms["position"] = terms["position"] * blow_up
        return terms

    monkeypatch.setattr(Toy, "loss_terms", loss_terms)
    run = tmp_path / "run"
    with pytest.raises(FloatingPointError) as info:
        tr.train(_config(steps=6, checkpoint_every=2), run, progress=False)
    message = str(info.value)
    assert "at step 5" in message and "checkpoint.pt holds step 2" in message, message
    assert f"bandprec train toy --out {run} --resume --lr 1e-05" in message, message
    assert tr.load_checkpoint(run / "checkpoint.pt")["step"] == 2  # rolled back: not the step-4 state
    assert not (run / "model.pt").exists() and not list(run.glob(".*.tmp"))
    assert isinstance(info.value, _error("DivergenceError"))

    on["blow"] = False
    result = tr.train(_config(steps=6, checkpoint_every=2, lr=1e-5), run, resume=True, progress=False)
    assert result.step == 6
    saved = json.loads((run / "config.json").read_text())
    assert saved["lr"] == 1e-5
    assert saved["changes"] == [{"step": 2, "key": "lr", "old": 1e-4, "new": 1e-5}]
    assert [float(r["lr"]) for r in _log(run)] == [1e-4, 1e-4, 1e-5, 1e-5, 1e-5, 1e-5]
    assert tr.load_run(run)[0].lr == 1e-5  # config.json with its changes still reads back as a config


def test_resume_may_change_lr_and_schedule_logged_but_not_the_experiment(tmp_path, capsys):
    run = tmp_path / "run"
    tr.train(_config(steps=4, checkpoint_every=2), run, progress=False)
    capsys.readouterr()
    tr.train(_config(steps=6, checkpoint_every=2, lr=2e-4, lr_decay=0.5, lr_decay_every=1), run, resume=True, progress=False)
    printed = capsys.readouterr().out
    for line in ("steps 4 → 6", "lr 0.0001 → 0.0002", "lr_decay 0.9 → 0.5", "lr_decay_every 100 → 1"):
        assert line in printed, printed
    changes = json.loads((run / "config.json").read_text())["changes"]
    assert {c["key"]: (c["step"], c["old"], c["new"]) for c in changes} == {
        "steps": (4, 4, 6), "lr": (4, 1e-4, 2e-4), "lr_decay": (4, 0.9, 0.5), "lr_decay_every": (4, 100, 1),
    }
    rows = _log(run)
    assert [float(r["lr"]) for r in rows[4:]] == [2e-4 * 0.5**4, 2e-4 * 0.5**5]  # the new schedule from step 4 on
    for key, value in [("seed", 1), ("batch_size", 3), ("optimizer", "Adam"), ("task_options", {"knots": 5})]:
        with pytest.raises(tr.CheckpointError, match=rf"differs from the run's in \['{key}'\].*train a new run"):
            tr.train(_config(steps=8, **{key: value}), run, resume=True, progress=False)
    assert json.loads((run / "config.json").read_text())["changes"] == changes  # refused resumes change nothing


# --- item 8: a full disk -----------------------------------------------------------------------------------------


class _FullDisk:
    """A real file whose writes fail with ENOSPC after the first 100 bytes."""

    def __init__(self, path, mode):
        self.fh = open(path, mode)  # noqa: SIM115 - closed by close()/__exit__
        self.written = 0

    def write(self, data):
        if self.written + len(data) > 100:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.written += len(data)
        return self.fh.write(data)

    def __getattr__(self, name):
        return getattr(self.fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.fh.close()


def test_a_full_disk_is_reported_and_leaves_no_temporary_file(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    tr.save_atomic({"format": 1, "step": 1, "model": {"w": torch.ones(3)}}, path)
    def full_disk_open(p, mode="r", *args, **kwargs):
        return _FullDisk(p, mode) if "checkpoint" in str(p) else builtins.open(p, mode, *args, **kwargs)

    monkeypatch.setattr(atomic, "open", full_disk_open, raising=False)  # the module that writes the run's files
    with pytest.raises(OSError, match=r"writing .*checkpoint\.pt failed.*disk may be full") as info:
        tr.save_atomic({"format": 1, "step": 2, "model": {"w": torch.zeros(300_000)}}, path)
    assert info.value.errno == errno.ENOSPC and isinstance(info.value, _error("BandprecError"))
    assert "inline_container" not in str(info.value)
    assert not (tmp_path / ".checkpoint.pt.tmp").exists()
    assert tr.load_checkpoint(path)["step"] == 1  # the old checkpoint is intact

    run = tmp_path / "run"  # the same inside a run: the error names the checkpoint; nothing is left behind
    with pytest.raises(OSError, match=r"writing .*run/checkpoint\.pt failed"):
        tr.train(_config(steps=4, checkpoint_every=2), run, progress=False)
    assert not list(run.glob(".*.tmp"))


# --- minor: config files and paths ------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "message"), [("", "is empty"), ("  \n", "is empty"), ("[1, 2]", "not a list"),
                                               ("null", "not null"), ("3", "not a number")])
def test_a_config_file_must_hold_a_json_object(tmp_path, text, message):
    path = tmp_path / "c.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"must hold a JSON object.*{message}|{message}.*JSON object") as info:
        tr.load_config(path)
    assert isinstance(info.value, _error("ConfigError"))


def test_dev_null_as_config_is_empty_not_missing():
    with pytest.raises(ValueError, match="is empty") as info:
        tr.load_config("/dev/null")
    assert isinstance(info.value, _error("ConfigError"))


def test_resolve_config_refuses_a_non_mapping():
    for data in ([], None, 3):
        with pytest.raises(ValueError, match="must be a JSON object") as info:
            tr.resolve_config(data)
        assert isinstance(info.value, _error("ConfigError"))


def test_an_empty_run_directory_name_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="run directory must not be empty") as info:
        tr.train(_config(steps=1), "", progress=False)
    assert isinstance(info.value, _error("ConfigError"))
    assert not (tmp_path / "config.json").exists()

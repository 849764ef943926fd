"""The trainer: bit-exact resume, atomic checkpoints, graceful stops, safe loading, config checks."""

from __future__ import annotations

import csv
import json
import os
import signal

import pytest
import torch
from _toy import Toy, ToySchedule

import bandprec
from bandprec.training import train as tr


@pytest.fixture(autouse=True)
def toy_registered():
    bandprec.register_task("toy", Toy)


def _config(**kw):
    return tr.resolve_config({"task": "toy", **kw})


def _log(run_dir):
    with open(run_dir / "log.csv", newline="") as fh:
        return [{k: v for k, v in row.items() if k != "time"} for row in csv.DictReader(fh)]


def _states_equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_resume_equals_uninterrupted_run_bit_for_bit(tmp_path):
    full = tr.train(_config(steps=7, checkpoint_every=2), tmp_path / "full", progress=False)
    part = tr.train(_config(steps=3, checkpoint_every=2), tmp_path / "part", progress=False)
    assert part.step == 3
    resumed = tr.train(_config(steps=7, checkpoint_every=2), tmp_path / "part", resume=True, progress=False)
    assert resumed.step == 7
    _states_equal(full.model.state_dict(), resumed.model.state_dict())
    assert resumed.schedule.blend == full.schedule.blend == 3.5  # task schedule state survived
    assert _log(tmp_path / "full") == _log(tmp_path / "part")
    final = tr.load_checkpoint(tmp_path / "part" / "model.pt")
    _states_equal(final["model"], full.model.state_dict())


def test_resume_after_losing_steps_since_checkpoint(tmp_path):
    """A kill after step 5 with checkpoints every 2: the log rows past step 4 are dropped and redone."""
    run = tmp_path / "run"
    tr.train(_config(steps=5, checkpoint_every=2), run, progress=False)
    ckpt = tr.load_checkpoint(run / "checkpoint.pt")
    assert ckpt["step"] == 5  # the end of a run is checkpointed
    # simulate the kill: put back the step-4 checkpoint, keep the log with step 5
    state4 = tr.train(_config(steps=4, checkpoint_every=2), tmp_path / "ref4", progress=False)
    tr.save_atomic(tr.load_checkpoint(tmp_path / "ref4" / "checkpoint.pt"), run / "checkpoint.pt")
    (run / "model.pt").unlink()
    assert len(_log(run)) == 5
    resumed = tr.train(_config(steps=6, checkpoint_every=2), run, resume=True, progress=False)
    ref = tr.train(_config(steps=6, checkpoint_every=2), tmp_path / "ref6", progress=False)
    _states_equal(ref.model.state_dict(), resumed.model.state_dict())
    assert _log(run) == _log(tmp_path / "ref6")
    assert state4.step == 4


def test_crash_between_write_and_rename_keeps_previous_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "run"
    real_replace = os.replace
    calls = {"n": 0}

    def failing_replace(src, dst):
        if str(dst).endswith("checkpoint.pt"):
            calls["n"] += 1
            if calls["n"] == 2:  # the second checkpoint "crashes" after writing, before renaming
                raise OSError("simulated crash before rename")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="simulated crash"):
        tr.train(_config(steps=6, checkpoint_every=2), run, progress=False)
    ckpt = tr.load_checkpoint(run / "checkpoint.pt")
    assert ckpt["step"] == 2  # the previous checkpoint is intact and loadable
    monkeypatch.setattr(os, "replace", real_replace)
    resumed = tr.train(_config(steps=6, checkpoint_every=2), run, resume=True, progress=False)
    ref = tr.train(_config(steps=6, checkpoint_every=2), tmp_path / "ref", progress=False)
    _states_equal(ref.model.state_dict(), resumed.model.state_dict())


def test_sigint_stops_after_the_step_and_checkpoints(tmp_path, monkeypatch):
    original = ToySchedule.update

    def update(self, step, terms):
        original(self, step, terms)
        if step == 3:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(ToySchedule, "update", update)
    result = tr.train(_config(steps=10, checkpoint_every=100), tmp_path / "run", progress=False)
    assert result.interrupted and result.step == 3
    assert tr.load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 3
    assert not (tmp_path / "run" / "model.pt").exists()


def test_refuses_to_overwrite_a_run(tmp_path):
    tr.train(_config(steps=2), tmp_path / "run", progress=False)
    with pytest.raises(tr.CheckpointError, match="already holds a run; pass --resume"):
        tr.train(_config(steps=2), tmp_path / "run", progress=False)


def test_resume_refuses_a_changed_config(tmp_path):
    tr.train(_config(steps=2), tmp_path / "run", progress=False)
    with pytest.raises(tr.CheckpointError, match=r"differs from the run's in \['batch_size'\]"):
        tr.train(_config(steps=4, batch_size=3), tmp_path / "run", resume=True, progress=False)


def test_a_kill_while_a_resume_trims_the_log_loses_no_history(tmp_path, monkeypatch):
    """Resuming drops the rows after the checkpoint; a kill in the middle of that (here: before the rename)
    leaves the whole old log, and the next resume completes it: every step logged exactly once."""
    run = tmp_path / "run"
    tr.train(_config(steps=5, checkpoint_every=2), run, progress=False)
    ref4 = tr.train(_config(steps=4, checkpoint_every=2), tmp_path / "ref4", progress=False)
    tr.save_atomic(tr.load_checkpoint(tmp_path / "ref4" / "checkpoint.pt"), run / "checkpoint.pt")  # killed after 5
    (run / "model.pt").unlink()
    before = (run / "log.csv").read_text()
    real_replace = os.replace

    def killed(src, dst):
        if str(dst).endswith("log.csv"):
            raise KeyboardInterrupt  # the process dies between writing the trimmed log and renaming it
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        tr.train(_config(steps=6, checkpoint_every=2), run, resume=True, progress=False)
    monkeypatch.setattr(os, "replace", real_replace)
    assert (run / "log.csv").read_text() == before  # nothing lost
    tr.train(_config(steps=6, checkpoint_every=2), run, resume=True, progress=False)
    assert [int(r["step"]) for r in _log(run)] == [1, 2, 3, 4, 5, 6]
    assert ref4.step == 4


def test_extending_a_cosine_run_is_refused_rather_than_jumping(tmp_path):
    """--resume --steps N on a cosine run would restart its decay on another curve (8e-8 → 4e-4 seen): refused."""
    tr.train(_config(steps=4, lr_schedule="cosine"), tmp_path / "run", progress=False)
    with pytest.raises(tr.CheckpointError, match="cosine schedule spans its 4 steps"):
        tr.train(_config(steps=8, lr_schedule="cosine"), tmp_path / "run", resume=True, progress=False)
    # a step schedule extends: its learning rate at a step does not depend on the run's length
    tr.train(_config(steps=4), tmp_path / "step", progress=False)
    assert tr.train(_config(steps=6), tmp_path / "step", resume=True, progress=False).step == 6


def test_config_records_the_task_options_in_full(tmp_path):
    tr.train(_config(steps=2), tmp_path / "run", progress=False)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["task_options"] == {"knots": 6}  # the toy task's defaults, though the config set none


def test_corrupt_and_untrusted_checkpoints_are_refused(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(tr.CheckpointError, match="not a readable bandprec checkpoint"):
        tr.load_checkpoint(bad)

    class Evil:
        def __reduce__(self):
            return (print, ("code ran",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": 1, "payload": Evil()}, evil)
    with pytest.raises(tr.CheckpointError, match="not a readable bandprec checkpoint"):
        tr.load_checkpoint(evil)  # weights_only=True refuses arbitrary pickles
    wrong = tmp_path / "wrong.pt"
    torch.save({"format": 99}, wrong)
    with pytest.raises(tr.CheckpointError, match="format 1"):
        tr.load_checkpoint(wrong)


def test_load_run_and_evaluate(tmp_path):
    result = tr.train(_config(steps=2), tmp_path / "run", progress=False)
    config, task, model = tr.load_run(tmp_path / "run")
    assert config.task == "toy" and config.steps == 2
    _states_equal(model.state_dict(), result.model.state_dict())
    metrics = task.evaluate(model, task.test_inputs())
    assert metrics["error_mean_mm"] > 0
    with pytest.raises(tr.CheckpointError, match="no such run directory"):
        tr.load_run(tmp_path / "nope")


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"steps": -1}, "steps must be a non-negative integer"),
        ({"lr": 0}, "lr must be positive"),
        ({"batch_size": 0}, "batch_size must be a positive integer"),
        ({"optimizer": "Nope"}, "optimizer must name a torch.optim class"),
        ({"lr_schedule": "wavy"}, "lr_schedule must be"),
        ({"colour": 1}, r"unknown config keys \['colour'\]"),
        ({"start_gradient": "some"}, "start_gradient must be none or exact"),
        ({"clip_grad_norm": -1.0}, "clip_grad_norm must be positive"),
    ],
)
def test_config_errors(overrides, message):
    with pytest.raises(ValueError, match=message):
        _config(**overrides)


def test_task_defaults_fill_the_config():
    config = _config()
    assert config.steps == 4 and config.workers == 0 and config.lr == 1e-4
    assert _config(steps=9).steps == 9


def test_divergence_is_reported(tmp_path):
    with pytest.raises(FloatingPointError, match="lower the learning rate"):
        tr.train(_config(steps=50, lr=1e6), tmp_path / "run", progress=False)


def test_plain_gradient_option_trains_and_differs(tmp_path):
    a = tr.train(_config(steps=2), tmp_path / "a", progress=False)
    b = tr.train(_config(steps=2, precondition=False, lr=1e-9), tmp_path / "b", progress=False)
    assert not torch.equal(a.model.q0, b.model.q0)


def test_task_residuals_reach_the_layer(monkeypatch):
    monkeypatch.setattr(Toy, "residuals", lambda self: [bandprec.TorqueEffort()])
    config = _config()
    layer = tr.build_layer(bandprec.load_task("toy"), config)
    assert layer.names == ["torque"]
    assert tr.build_layer(Toy(), config).names == ["torque"]
    monkeypatch.undo()
    assert tr.build_layer(Toy(), config).names == ["torque", "torque_limit", "velocity_limit"]


def test_the_progress_bar_shows_the_terms_with_their_units():
    from bandprec_catching import Catching

    from bandprec.training.train import _postfix

    row = {"step": 3, "lr": 1e-3, "torque": 9.5, "position": 1.25e-3, "w_position": 1e3, "x_q0_0": 0.1, "time": 2.0}
    assert _postfix(row, Catching.term_units) == "torque=9.5 position=0.00125 m²"
    assert set(Catching.term_units) <= set(Catching().schedule().weights(1))  # units only for terms the task has

"""Command faults from the fault probe (issue 15): corrupt models, the resume command after a blow-up, config files
that are no JSON object, an empty --out, internal errors told apart from user errors, a closed pipe."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from _toy import Toy

import bandprec
from bandprec.cli import main
from bandprec.training import train as tr

BIN = Path(sys.executable).with_name("bandprec")


@pytest.fixture(autouse=True)
def toy_registered(monkeypatch):
    bandprec.register_task("toy", Toy)
    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)  # main() replaces it


def cli(capsys, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def one_line(err: str, pattern: str, kind: str = "error") -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and re.match(f"bandprec: {kind}: ", lines[0]), err
    assert re.search(pattern, lines[0]), lines[0]
    return lines[0]


def test_eval_refuses_a_corrupted_or_non_finite_model(tmp_path, capsys):
    run = tmp_path / "run"
    tr.train(tr.resolve_config({"task": "toy", "steps": 2}), run, progress=False)
    good = (run / "model.pt").read_bytes()
    state = torch.load(run / "model.pt", weights_only=True)
    data = bytearray(good)
    at = data.find(state["model"]["q0"].numpy().tobytes())
    data[at] ^= 1  # one flipped bit in the weights
    (run / "model.pt").write_bytes(bytes(data))
    code, _, err = cli(capsys, "eval", str(run))
    assert code == 2
    one_line(err, "model.pt is corrupted: checksum mismatch")
    assert not (run / "eval.json").exists()

    state["model"]["net.2.bias"][0] = float("inf")
    torch.save({k: v for k, v in state.items() if k != "sha256"}, run / "model.pt")  # no checksum: an older file
    code, _, err = cli(capsys, "eval", str(run))
    assert code == 2
    one_line(err, r"non-finite values .*'model/net\.2\.bias'")
    assert not (run / "eval.json").exists()


def test_a_blow_up_names_the_command_that_resumes_it_with_a_lower_lr(tmp_path, capsys, monkeypatch):
    on = {"blow": True}
    original = Toy.loss_terms

    def loss_terms(self, inputs, trajectory, q_out):
        terms = original(self, inputs, trajectory, q_out)
        return {"position": terms["position"] * 1e9} if on["blow"] and self.blend >= 2.0 else terms

    monkeypatch.setattr(Toy, "loss_terms", loss_terms)
    run = tmp_path / "run"
    code, _, err = cli(capsys, "train", "toy", "--steps", "6", "--out", str(run), "--quiet")
    assert code == 2
    line = one_line(err, r"training diverged at step 5.*checkpoint\.pt holds step 2")
    command = shlex.split(line.split(": bandprec ", 1)[1])
    assert command == ["train", "toy", "--out", str(run), "--resume", "--lr", "1e-05"], line
    on["blow"] = False
    code, out, err = cli(capsys, *command, "--quiet")
    assert code == 0, err
    assert "at step 2: lr 0.0001 → 1e-05" in out, out
    saved = json.loads((run / "config.json").read_text())
    assert saved["lr"] == 1e-5 and saved["changes"] == [{"step": 2, "key": "lr", "old": 1e-4, "new": 1e-5}]
    code, out, err = cli(capsys, "train", "toy", "--steps", "8", "--out", str(run), "--resume", "--lr-decay", "0.5",
                         "--lr-decay-every", "3", "--quiet")
    assert code == 0, err
    assert [c["key"] for c in json.loads((run / "config.json").read_text())["changes"]] == [
        "lr", "steps", "lr_decay", "lr_decay_every"]
    code, _, err = cli(capsys, "train", "toy", "--out", str(run), "--resume", "--seed", "3", "--quiet")
    assert code == 2
    one_line(err, r"differs from the run's in \['seed'\]")


@pytest.mark.parametrize(("text", "pattern"), [(None, r"/dev/null is empty"), ("[]", r"must hold a JSON object.*not a list"),
                                               ("null", "not null"), ("2.5", "not a number"), ('"lr"', "not a string")])
def test_a_config_that_is_no_json_object_is_a_one_line_error(tmp_path, capsys, text, pattern):
    path = "/dev/null"
    if text is not None:
        path = str(tmp_path / "config.json")
        Path(path).write_text(text)
    code, _, err = cli(capsys, "train", "toy", "--config", path, "--out", str(tmp_path / "run"), "--quiet")
    assert code == 2
    one_line(err, pattern)


def test_an_empty_out_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for args in (["train", "toy", "--out", "", "--quiet"], ["train", "toy", "--out", " ", "--quiet"], ["eval", ""],
                 ["plot", str(tmp_path), "--out", ""]):
        code, _, err = cli(capsys, *args)
        assert code == 2, (args, err)
        one_line(err, "must not be empty")
    assert not (tmp_path / "runs").exists() and not (tmp_path / "config.json").exists()


def test_internal_errors_are_told_apart_from_user_errors(tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    tr.train(tr.resolve_config({"task": "toy", "steps": 1}), run, progress=False)
    monkeypatch.setattr(Toy, "evaluate", lambda self, model, inputs: np.reshape(np.zeros(3), (2, 2)))  # a bug in a library call
    code, _, err = cli(capsys, "eval", str(run))
    assert code == 1
    one_line(err, r"cannot reshape", kind=r"internal error \(ValueError; rerun with --traceback\)")

    bandprec.register_task("refusing", Refusing)  # a plugin task whose own validation raises ValueError: a user error
    tr.train(tr.resolve_config({"task": "refusing", "steps": 1}), tmp_path / "refusing", progress=False)
    code, _, err = cli(capsys, "eval", str(tmp_path / "refusing"))
    assert code == 2
    one_line(err, "cannot be evaluated on that input")
    code, _, err = cli(capsys, "train", "toy", "--out", str(tmp_path / "r2"), "--config", str(_write(tmp_path, {
        "task_options": {"colour": 1}})), "--quiet")  # an unknown task option: raised in bandprec.tasks
    assert code == 2
    one_line(err, "colour")


class Refusing(Toy):
    def evaluate(self, model, inputs):
        raise ValueError("this model cannot be evaluated on that input")


def _write(tmp_path: Path, data: object) -> Path:
    path = tmp_path / "c.json"
    path.write_text(json.dumps(data))
    return path


def test_eval_into_a_closed_pipe_is_quiet_and_still_writes_eval_json(tmp_path):
    """`bandprec eval RUN | head` with the reader gone: no "[Errno 32] Broken pipe", exit 0, eval.json written.
    Both with stdout buffered as in a shell (the output then fails only when Python flushes it at exit) and
    unbuffered (the first print fails)."""
    run = tmp_path / "run"
    tiny = {"task_options": {"knots": 8, "hidden": 8, "test_grid": 2, "reach_time": None}, "workers": 0}
    tr.train(tr.resolve_config({"task": "reaching", "steps": 1, **tiny}), run, progress=False)
    buffered = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    for env, args in [(buffered, ["eval", str(run)]), ({**buffered, "PYTHONUNBUFFERED": "1"}, ["eval", str(run)]),
                      (buffered, ["tasks"])]:
        (run / "eval.json").unlink(missing_ok=True)
        read, write = os.pipe()
        os.close(read)
        try:
            proc = subprocess.run([str(BIN), *args], stdout=write, stderr=subprocess.PIPE, text=True, timeout=120, env=env)
        finally:
            os.close(write)
        assert proc.returncode == 0, proc.stderr
        assert "Broken pipe" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
        assert args == ["tasks"] or (run / "eval.json").is_file()


def test_every_problem_of_the_task_options_is_printed(capsys, tmp_path):
    """A config error lists one problem per line; the command prints each, not just the first."""
    config = tmp_path / "bad.json"
    config.write_text(json.dumps({"task_options": {"knots": "8", "hidden": 0}}))
    code, _, err = cli(capsys, "train", "reaching", "--out", str(tmp_path / "run"), "--config", str(config))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 2 and all(line.startswith("bandprec: error: task Reaching:") for line in lines)
    assert "knots" in lines[0] and "hidden" in lines[1]
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("key", ["torque_limit_fraction", "velocity_limit_fraction"])
@pytest.mark.parametrize("value", ["0.5", 1.0, -0.1, True])
def test_limit_fractions_are_checked_before_the_run_directory_is_made(capsys, tmp_path, key, value):
    config = tmp_path / "bad.json"
    config.write_text(json.dumps({key: value}))
    code, _, err = cli(capsys, "train", "toy", "--out", str(tmp_path / "run"), "--config", str(config))
    assert code == 2 and f"{key} must lie in [0, 1)" in err
    assert not (tmp_path / "run").exists()

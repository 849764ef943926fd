"""The bandprec command: listing, training, evaluation, kill-and-resume, one-line errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _fuzz import run_here

BIN = Path(sys.executable).with_name("bandprec")
TINY = {"task_options": {"knots": 8, "hidden": 8, "test_grid": 2, "reach_time": None}, "workers": 0, "checkpoint_every": 2,
        "lr_schedule": "step"}  # a schedule that runs can be resumed with other --steps (a cosine one refuses)


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN), *args], capture_output=True, text=True, timeout=timeout)


def here(*args: str) -> subprocess.CompletedProcess:
    """``bandprec ARGS`` by its main() in this process, argparse's exits included: the words and exit codes of the
    command without an interpreter's start (≈ 5 s each, torch's import). The process itself, its entry points,
    signals and pipes, is what the tests that ``run`` it check."""
    code, out, err = run_here(list(args), exits=True)
    return subprocess.CompletedProcess(args, code, out, err)


def one_line_error(proc: subprocess.CompletedProcess, pattern: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bandprec: error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    import re

    assert re.search(pattern, lines[0]), lines[0]


def start_until_checkpoint(cmd: list[str], out: Path) -> subprocess.Popen:
    """Start a training command and return once it has written its first checkpoint."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (out / "checkpoint.pt").exists() and time.time() < deadline:
        time.sleep(0.05)
    assert (out / "checkpoint.pt").exists(), "no checkpoint within 60 s"
    return proc


@pytest.fixture
def tiny_config(tmp_path):
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(TINY))
    return path


def test_tasks_lists_reaching():
    proc = run("tasks")
    assert proc.returncode == 0
    assert any(line.startswith("reaching ") for line in proc.stdout.splitlines())


@pytest.mark.parametrize("sub", [[], ["tasks"], ["train"], ["eval"], ["plot"]])
def test_help(sub):
    proc = here(*sub, "--help")
    assert proc.returncode == 0 and "usage: bandprec" in proc.stdout


def test_train_eval_round_trip(tmp_path, tiny_config):
    out = tmp_path / "run"
    proc = here("train", "reaching", "--steps", "3", "--config", str(tiny_config), "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert (out / "model.pt").is_file() and (out / "log.csv").is_file() and (out / "config.json").is_file()
    proc = here("eval", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "position_error_mean_mm" in proc.stdout
    metrics = json.loads((out / "eval.json").read_text())
    assert metrics["test_targets"] == 8.0 and metrics["position_error_mean_mm"] > 0
    proc = here("plot", str(out))
    assert proc.returncode == 0, proc.stderr
    png = out / "training.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    one_line_error(here("plot", str(tmp_path / "nowhere")), "no training log")


def test_kill_and_resume(tmp_path, tiny_config):
    out = tmp_path / "run"
    cmd = [str(BIN), "train", "reaching", "--steps", "400", "--config", str(tiny_config), "--out", str(out), "--quiet"]
    proc = start_until_checkpoint(cmd, out)
    time.sleep(0.3)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert not (out / "model.pt").exists()
    import torch

    saved = torch.load(out / "checkpoint.pt", weights_only=True)["step"]
    logged = len((out / "log.csv").read_text().splitlines()) - 1
    assert logged >= saved  # the steps after the checkpoint are lost, no more
    # the kill was real (a process of its own); the resume needs none
    done = here("train", "reaching", "--steps", str(saved + 6), "--out", str(out), "--resume", "--quiet")
    assert done.returncode == 0, done.stderr
    assert (out / "model.pt").is_file()
    steps = [int(line.split(",")[0]) for line in (out / "log.csv").read_text().splitlines()[1:]]
    assert steps == list(range(1, saved + 7))  # one row per step, none lost or duplicated


def test_ctrl_c_checkpoints_and_tells_how_to_resume(tmp_path, tiny_config):
    out = tmp_path / "run"
    cmd = [str(BIN), "train", "reaching", "--steps", "100000", "--config", str(tiny_config), "--out", str(out), "--quiet"]
    proc = start_until_checkpoint(cmd, out)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "--resume" in stdout and "Traceback" not in stderr


def test_errors_are_one_line(tmp_path, tiny_config):
    one_line_error(here("train", "nosuchtask"), r"unknown task 'nosuchtask'; known tasks: .*reaching")
    one_line_error(here("eval", str(tmp_path / "missing")), "no such run directory")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    one_line_error(here("train", "reaching", "--config", str(bad)), "cannot parse config file")
    bad.write_text(json.dumps({"lr": -1}))
    one_line_error(here("train", "reaching", "--config", str(bad), "--out", str(tmp_path / "x")), "lr must be positive")
    one_line_error(here("train", "reaching", "--steps", "-3", "--out", str(tmp_path / "y")), "steps must be")
    one_line_error(here("train", "reaching", "--out", str(tmp_path / "nothing"), "--resume"), "no run to resume")
    out = tmp_path / "run"
    assert here("train", "reaching", "--steps", "2", "--config", str(tiny_config), "--out", str(out), "--quiet").returncode == 0
    (out / "model.pt").write_bytes(b"garbage")
    one_line_error(here("eval", str(out)), "not a readable bandprec checkpoint")
    one_line_error(here("train", "reaching", "--config", str(tiny_config), "--out", str(out)), "already holds a run")


def test_argument_errors_exit_nonzero():
    proc = here("train")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    proc = here("frobnicate")
    assert proc.returncode == 2 and "invalid choice" in proc.stderr


@pytest.mark.skipif(os.name != "posix", reason="signals")
def test_module_entry_point():
    proc = subprocess.run([sys.executable, "-m", "bandprec.cli", "tasks"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "reaching" in proc.stdout


def test_output_into_a_closed_pipe_is_quiet():
    """`bandprec … | head` whose reader has gone: no "[Errno 32] Broken pipe", exit 0."""
    read, write = os.pipe()
    os.close(read)  # the reader is gone before the first line is written
    try:
        proc = subprocess.run([str(BIN), "tasks"], stdout=write, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write)
    assert proc.returncode == 0, proc.stderr
    assert "Broken pipe" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr

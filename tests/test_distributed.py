"""Data-parallel training (docs/training.md): 2 ranks against 1 process, resume and Ctrl-C under 2 ranks, a failing
rank, the sweep's table. The ranks run the toy task through ``tests/_toy_cli.py`` (``--nproc 2``: torch's elastic
launcher, gloo)."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _toy import Toy

import bandprec
from bandprec.training import train as tr
from bandprec.training.distributed import Ranks
from bandprec.training.sweep import expand_grid, sweep

CLI = Path(__file__).resolve().with_name("_toy_cli.py")


@pytest.fixture(autouse=True)
def toy_registered():
    bandprec.register_task("toy", Toy)


def _ranks(*args, env=None, timeout=120, **kwargs):
    """``bandprec ARGS`` with the toy task registered, as a subprocess."""
    return subprocess.run([sys.executable, str(CLI), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})}, **kwargs)


def _rows(run):
    with open(run / "log.csv", newline="") as fh:
        return [{k: float(v) for k, v in r.items() if k != "time"} for r in csv.DictReader(fh)]


def _close(a, b, rtol):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=rtol, atol=1e-14, msg=k)


def _leftovers(marker: str) -> list[str]:
    """Processes whose command line names ``marker`` (a run directory), after a short grace."""
    for _ in range(50):
        found = []
        for pid in os.listdir("/proc"):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if pid.isdigit() and int(pid) != os.getpid() and marker in cmd:
                found.append(f"{pid}: {cmd}")
        if not found:
            return []
        time.sleep(0.1)
    return found


def test_shares_cover_the_batch_in_order():
    assert [Ranks(r, 3).share(16) for r in range(3)] == [slice(0, 5), slice(5, 11), slice(11, 16)]
    assert [Ranks(r, 2).share(1) for r in range(2)] == [slice(0, 0), slice(0, 1)]


def test_two_ranks_give_the_gradients_and_parameters_of_one_process_and_resume(tmp_path):
    """Step 1 under 2 ranks (its SGD step is −lr·gradient), then resumed under 2 ranks to step 3."""
    one = tr.train(tr.resolve_config({"task": "toy", "steps": 1}), tmp_path / "one1", progress=False)
    three = tr.train(tr.resolve_config({"task": "toy", "steps": 3}), tmp_path / "one3", progress=False)
    run = tmp_path / "two"
    done = _ranks("train", "toy", "--steps", 1, "--out", run, "--nproc", 2, "--quiet")
    assert done.returncode == 0, done.stderr
    torch.manual_seed(0)
    start = Toy().build_model().state_dict()
    lr = tr.resolve_config({"task": "toy"}).lr
    two = tr.load_checkpoint(run / "model.pt")["model"]
    grads = {k: (start[k] - v) / lr for k, v in two.items()}
    _close(grads, {k: (start[k] - v) / lr for k, v in one.model.state_dict().items()}, rtol=1e-9)
    done = _ranks("train", "toy", "--steps", 3, "--out", run, "--resume", "--nproc", 2, "--quiet")
    assert done.returncode == 0, done.stderr
    assert "resumed at step 1: steps 1 → 3" in done.stdout and done.stdout.count("trained toy") == 1, done.stdout
    _close(tr.load_checkpoint(run / "model.pt")["model"], three.model.state_dict(), rtol=1e-10)
    rows, ref = _rows(run), _rows(tmp_path / "one3")
    assert [r["step"] for r in rows] == [1, 2, 3]
    for a, b in zip(rows, ref):
        assert a == pytest.approx(b, rel=1e-9)


def test_ctrl_c_stops_every_rank_at_the_same_step_and_the_run_resumes(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, str(CLI), "train", "toy", "--steps", "6", "--out", str(run), "--nproc", "2",
                             "--quiet"], env={**os.environ, "FAULT_STEP_SLEEP": "0.4"}, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90
    while not ((run / "log.csv").exists() and len((run / "log.csv").read_text().splitlines()) >= 3):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C: the launcher and every rank
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    step = tr.load_checkpoint(run / "checkpoint.pt")["step"]
    assert f"stopped at step {step}; continue with: bandprec train toy --out {run} --resume --nproc 2" in out, out
    assert err == "" and 2 <= step < 6 and len(_rows(run)) == step
    assert _leftovers(str(run)) == []
    done = _ranks("train", "toy", "--steps", 6, "--out", run, "--resume", "--nproc", 2, "--quiet")
    assert done.returncode == 0, done.stderr
    ref = tr.train(tr.resolve_config({"task": "toy", "steps": 6}), tmp_path / "ref", progress=False)
    _close(tr.load_checkpoint(run / "model.pt")["model"], ref.model.state_dict(), rtol=1e-10)


def test_a_failing_rank_ends_the_run_with_one_line_naming_it(tmp_path):
    run = tmp_path / "run"
    t0 = time.monotonic()
    done = _ranks("train", "toy", "--steps", 50, "--out", run, "--nproc", 2, "--quiet", env={"FAULT_RANK_ERROR": "1:4"})
    assert time.monotonic() - t0 < 60  # no hang
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 1 and len(lines) == 1, done.stderr
    assert lines[0] == "bandprec: internal error (RuntimeError; rerun with --traceback): rank 1: injected failure at step 4"
    assert _leftovers(str(run)) == []
    assert tr.load_checkpoint(run / "checkpoint.pt")["step"] == 2  # the last checkpoint is kept: --resume continues


def test_nproc_is_refused_under_torchrun_and_checked(capsys, monkeypatch):
    from bandprec.cli import main

    assert main(["train", "toy", "--nproc", "0"]) == 2
    assert "--nproc must be a positive number" in capsys.readouterr().err
    assert main(["train", "toy", "--nproc", "17"]) == 2
    assert "--nproc 17 exceeds the batch of 16 samples" in capsys.readouterr().err
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["train", "toy", "--nproc", "2"]) == 2
    assert "under torchrun leave it out" in capsys.readouterr().err


def test_the_sweep_writes_one_table(tmp_path):
    grid = {"lr": [1e-4, 2e-4], "task_options.knots": [4]}
    assert [name for name, _, _ in expand_grid({}, grid)] == ["000_lr=0.0001_knots=4", "001_lr=0.0002_knots=4"]
    table = sweep("toy", {"steps": 2}, grid, tmp_path / "sweep", nproc=2, report=lambda line: None)
    with open(table, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["lr"], r["task_options.knots"], r["status"], r["steps"]) for r in rows] == [
        ("0.0001", "4", "done", "2"), ("0.0002", "4", "done", "2")]
    assert all(float(r["eval_error_mean_mm"]) > 0 and float(r["total"]) > 0 for r in rows)
    assert (tmp_path / "sweep" / "sweep.md").read_text().startswith("| run | lr | task_options.knots | status |")
    tr.train(tr.resolve_config({"task": "toy", "steps": 2, "lr": 2e-4, "workers": 0,
                                "task_options": {"knots": 4}}), tmp_path / "ref", progress=False)
    assert float(rows[1]["total"]) == _rows(tmp_path / "ref")[-1]["total"]  # each run is the run of one process

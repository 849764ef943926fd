"""The training command's low items of issue 27: config values that torch rejects, huge and deeply nested values,
damaged and deleted logs, negative numbers in exponent notation, a full disk on eval, a resumed run's config.json
as --config, the rank named when one is killed, and a Ctrl-C while the interpreter exits."""

from __future__ import annotations

import builtins
import errno
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from _fuzz import run_here
from _toy import Toy

import bandprec
from bandprec.training import atomic
from bandprec.training.rundir import load_checkpoint


@pytest.fixture(autouse=True)
def toy_registered():
    bandprec.register_task("toy", Toy)


def _train(tmp_path: Path, *args: str, config: dict | None = None) -> tuple[int, str, str]:
    extra = []
    if config is not None:
        path = tmp_path / "config.json"
        path.write_text(json.dumps(config))
        extra = ["--config", str(path)]
    return run_here(["train", "toy", "--out", str(tmp_path / "run"), "--steps", "2", "--quiet", *extra, *args])


@pytest.mark.parametrize(("args", "config", "message"), [
    (["--seed", str(10**30)], None, "seed must be an integer in [-2**63, 2**64)"),
    ([], {"seed": -(2**63) - 1}, "seed must be an integer in [-2**63, 2**64)"),
    ([], {"optimizer": "Adam", "optimizer_options": {"betas": [2, 3]}}, "bad optimizer_options for Adam: Invalid beta"),
    ([], {"optimizer": "SGD", "optimizer_options": {"momentum": -1}}, "bad optimizer_options for SGD: Invalid momentum"),
])
def test_values_torch_rejects_are_config_errors(tmp_path, args, config, message):
    code, _, err = _train(tmp_path, *args, config=config)
    assert code == 2 and err.startswith("bandprec: error: ") and message in err, err


@pytest.mark.parametrize("depth", [40, 1500])
def test_a_deeply_nested_config_is_a_config_error(tmp_path, depth):
    path = tmp_path / "deep.json"
    path.write_text('{"task_options": {"knots": ' + "[" * depth + "]" * depth + "}}")
    code, _, err = run_here(["train", "toy", "--config", str(path), "--out", str(tmp_path / "run")])
    assert code == 2 and err.startswith(f"bandprec: error: cannot parse config file {path}" if depth > 1000 else
                                        f"bandprec: error: config file {path} nests"), err
    assert "nest" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("key", ["lr", "optimizer", "lr_schedule", "no_such_key" * 1_000_000])
def test_a_huge_config_value_is_not_echoed(tmp_path, key):
    code, _, err = _train(tmp_path, config={key: "x" * 5_000_000} if key != "lr" else {"lr": [0.1] * 1_000_000})
    assert code == 2 and err.startswith("bandprec: error: ") and len(err) < 2_200, err[:300]


def test_a_damaged_log_fails_the_resume_naming_it(tmp_path):
    code, _, err = _train(tmp_path)
    assert code == 0, err
    run = tmp_path / "run"
    log = (run / "log.csv").read_text()
    header, rows = log.split("\n", 1)
    (run / "log.csv").write_text(f"{header}\n{header}\n{rows}")  # two runs wrote one log: the header twice
    before = (run / "config.json").read_text()
    code, _, err = run_here(["train", "toy", "--out", str(run), "--steps", "4", "--resume", "--quiet"])
    assert code == 2 and f"{run / 'log.csv'} is damaged (line 2 has no step number" in err, err
    assert (run / "config.json").read_text() == before and load_checkpoint(run / "checkpoint.pt")["step"] == 2


def test_a_deleted_log_is_reported_on_resume(tmp_path):
    assert _train(tmp_path)[0] == 0
    run = tmp_path / "run"
    (run / "log.csv").unlink()
    with pytest.warns(UserWarning, match=r"log\.csv is missing \(deleted\?\): the resumed run's log holds only the steps "
                                         r"after 2"):
        code, _, err = run_here(["train", "toy", "--out", str(run), "--steps", "4", "--resume", "--quiet"])
    assert code == 0, err
    assert [line.split(",")[0] for line in (run / "log.csv").read_text().splitlines()] == ["step", "3", "4"]


def test_a_negative_number_in_exponent_notation_is_a_value():
    from bandprec.cli import build_parser

    args = build_parser().parse_args(["train", "toy", "--lr", "-9.254e-1", "--lr-decay", "-1E3", "--seed", "-3"])
    assert (args.lr, args.lr_decay, args.seed) == (-0.9254, -1000.0, -3)
    code, _, err = run_here(["train", "toy", "--lr", "-9.254e-1"])
    assert code == 2 and err == "bandprec: error: --lr must be a positive number, got -0.9254\n", err


def test_eval_on_a_full_disk_names_the_file_and_does_not_advise_a_resume(tmp_path, monkeypatch):
    assert _train(tmp_path)[0] == 0
    run = tmp_path / "run"

    def full_disk_open(p, mode="r", *args, **kwargs):
        if "eval.json" in str(p):
            raise OSError(errno.ENOSPC, "No space left on device")
        return builtins.open(p, mode, *args, **kwargs)

    monkeypatch.setattr(atomic, "open", full_disk_open, raising=False)
    code, _, err = run_here(["eval", str(run)])
    assert code == 2 and f"writing {run / 'eval.json'} failed: No space left on device" in err, err
    assert "the disk may be full: free space and run the command again" in err and "resume" not in err


def test_a_full_disk_while_training_still_advises_the_resume(tmp_path, monkeypatch):
    def full_disk_open(p, mode="r", *args, **kwargs):
        if "checkpoint" in str(p):
            raise OSError(errno.ENOSPC, "No space left on device")
        return builtins.open(p, mode, *args, **kwargs)

    monkeypatch.setattr(atomic, "open", full_disk_open, raising=False)
    code, _, err = _train(tmp_path)
    assert code == 2 and "checkpoint.pt failed" in err and "free space and resume (--resume)" in err, err


def test_a_resumed_runs_config_is_a_config_file(tmp_path):
    run = tmp_path / "run"
    assert _train(tmp_path)[0] == 0
    code, _, err = run_here(["train", "toy", "--out", str(run), "--steps", "4", "--resume", "--quiet"])
    assert code == 0 and "changes" in json.loads((run / "config.json").read_text()), err
    with pytest.warns(UserWarning, match="its 'changes' .* are left out"):
        code, _, err = run_here(["train", "toy", "--config", str(run / "config.json"), "--out", str(tmp_path / "again"),
                                 "--quiet"])
    assert code == 0, err
    again = json.loads((tmp_path / "again" / "config.json").read_text())
    assert again == {k: v for k, v in json.loads((run / "config.json").read_text()).items() if k != "changes"}


def test_the_killed_rank_is_named_not_the_rank_that_lost_contact_with_it(capsys):
    """Killing rank 1 of --nproc 2 named rank 0 (its failure has the same whole-second timestamp, and came first)."""
    from bandprec.training.launch import PEER_EXIT, _report_failure

    def failure(exitcode: int, pid: int) -> SimpleNamespace:
        return SimpleNamespace(exitcode=exitcode, pid=pid, timestamp=1_700_000_000, error_file_data={},
                               signal_name=lambda: "SIGKILL" if exitcode < 0 else "")

    assert _report_failure({0: failure(PEER_EXIT, 100), 1: failure(-signal.SIGKILL, 101)}) == 2
    assert capsys.readouterr().err == (
        "bandprec: error: rank 1 (pid 101) was killed by SIGKILL; the run stopped (continue it with --resume)\n")
    assert _report_failure({1: failure(PEER_EXIT, 101), 0: failure(1, 100)}) == 2  # rank 0 crashed, rank 1 lost it
    assert capsys.readouterr().err.startswith("bandprec: error: rank 0 (pid 100) ended with exit code 1;")


@pytest.mark.parametrize("when", ["atexit", "after main"])
def test_a_ctrl_c_while_the_interpreter_exits_ends_with_130(when):
    """The command's work is done, its output written; a SIGINT then ended it with -2 (the signal) and a traceback."""
    interrupt = "os.kill(os.getpid(), signal.SIGINT); time.sleep(5)"
    script = (
        "import atexit, os, signal, sys, time\nfrom bandprec.cli import main\n"
        + (f"atexit.register(lambda: ({interrupt.replace('; ', ', ')}))\ncode = main()\n" if when == "atexit" else
           f"code = main()\n{interrupt}\n")
        + "sys.exit(code)\n"
    )
    done = subprocess.run([sys.executable, "-c", script, "tasks"], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert done.returncode == 130 and "Traceback" not in done.stderr, (done.returncode, done.stderr)
    assert done.stdout.strip(), done.stdout  # the command ran

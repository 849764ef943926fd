"""Nothing lost, nothing overwritten, round two (issue 27, the training side): bandprec writes only regular files or
new paths, never follows a link planted in a run directory, never writes a replay over a run's own files; a run
directory is one process's at a time (a lock naming its holder), and a killed sweep leaves no worker behind."""

from __future__ import annotations

import json
import os
import shlex
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _fuzz import run_here
from _toy import Toy

import bandprec
from bandprec.errors import CheckpointError, WriteError
from bandprec.training import train as tr
from bandprec.training.atomic import write_atomic
from bandprec.training.rundir import load_checkpoint, save_atomic
from bandprec.training.runlock import LOCK, RunDirBusy, RunLock

TESTS = Path(__file__).resolve().parent
CLI = TESTS / "_toy_cli.py"


@pytest.fixture(autouse=True)
def toy_registered():
    bandprec.register_task("toy", Toy)


def _config(steps: int, **fields) -> tr.TrainConfig:
    return tr.resolve_config({"task": "toy", "steps": steps, **fields})


def _precious(tmp_path: Path) -> Path:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    return victim


# -- write targets ---------------------------------------------------------------------------------------------------


def test_a_fifo_is_refused_and_stays_a_fifo(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(WriteError, match=r"refusing to write .*pipe: it is a FIFO"):
        write_atomic(fifo, b"data")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and sorted(os.listdir(tmp_path)) == ["pipe"]


def test_a_device_is_refused_without_being_replaced(tmp_path):
    """/dev/null as root: the writer replaced it by a regular file. Only a writer that refuses a FIFO (no device,
    but the same check) is pointed at it, so that this test can never break the machine."""
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(WriteError):
        write_atomic(fifo, b"data")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert stat.S_ISCHR(os.lstat("/dev/null").st_mode)
    for write in (lambda: write_atomic("/dev/null", b"data"), lambda: save_atomic({"format": 1}, "/dev/null")):
        with pytest.raises(WriteError, match="refusing to write /dev/null: it is a device"):
            write()
        assert stat.S_ISCHR(os.lstat("/dev/null").st_mode) and not os.path.lexists("/dev/.null.tmp")


def test_a_directory_is_refused_before_anything_is_written(tmp_path):
    (tmp_path / "out").mkdir()
    with pytest.raises(WriteError, match=r"refusing to write .*out: it is a directory"):
        write_atomic(tmp_path / "out", b"data")
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_a_link_at_the_target_is_refused_and_left_as_it_is(tmp_path):
    victim = _precious(tmp_path)
    link = tmp_path / "replay.html"
    link.symlink_to(victim)
    with pytest.raises(WriteError, match=r"replay\.html: it is a symbolic link"):
        write_atomic(link, b"data")
    assert link.is_symlink() and victim.read_text() == "precious"


@pytest.mark.parametrize("name", ["checkpoint.pt", "config.json", "eval.json", "log.csv"])
def test_a_link_planted_at_the_temporary_is_not_followed(tmp_path, name):
    victim = _precious(tmp_path)
    (tmp_path / f".{name}.tmp").symlink_to(victim)
    write_atomic(tmp_path / name, b"new")
    assert victim.read_text() == "precious" and (tmp_path / name).read_bytes() == b"new"
    assert not os.path.lexists(tmp_path / f".{name}.tmp")


def test_links_planted_in_a_run_directory_are_not_followed(tmp_path):
    run = tmp_path / "run"
    tr.train(_config(4), run, progress=False)
    victim = _precious(tmp_path)
    for name in (".checkpoint.pt.tmp", ".config.json.tmp", ".eval.json.tmp", ".log.csv.tmp", ".model.pt.tmp"):
        (run / name).symlink_to(victim)
    tr.train(_config(6), run, resume=True, progress=False)  # rewrites the log, the config, checkpoints, the model
    code, _, err = run_here(["eval", str(run)])
    assert code == 0, err
    assert victim.read_text() == "precious" and load_checkpoint(run / "model.pt")["step"] == 6


def test_a_link_planted_at_the_log_is_refused(tmp_path):
    victim = _precious(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "log.csv").symlink_to(victim)
    with pytest.raises(WriteError, match=r"run/log\.csv: it is a symbolic link"):
        tr.train(_config(2), run, progress=False)
    assert victim.read_text() == "precious"
    (run / "log.csv").unlink()
    tr.train(_config(2), run, progress=False)
    (run / "log.csv").unlink()
    (run / "log.csv").symlink_to(victim)  # a resume appends to the log: refused too
    code, _, err = run_here(["train", "toy", "--out", str(run), "--steps", "4", "--resume", "--quiet"])
    assert code == 2 and "log.csv: it is a symbolic link" in err, err
    assert victim.read_text() == "precious"


def test_show_refuses_to_write_over_the_runs_own_files(tmp_path):
    run = tmp_path / "run"
    tr.train(_config(2), run, progress=False)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    os.link(run / "model.pt", tmp_path / "model-copy.html")
    for target in [*(run / name for name in before), tmp_path / "model-copy.html"]:
        code, _, err = run_here(["show", str(run), "--html", str(target)])
        assert code == 2 and f"refusing to write the replay to {target}: it is a file of the run" in err, err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


# -- the run directory's lock ----------------------------------------------------------------------------------------


def test_a_second_process_is_refused_naming_the_directory_and_the_holder(tmp_path):
    with RunLock(tmp_path, "train"):
        with pytest.raises(RunDirBusy) as info:
            RunLock(tmp_path, "eval").acquire()
        assert f"{tmp_path} is in use by another bandprec process (pid {os.getpid()}, train)" in str(info.value)
        with pytest.raises(RunDirBusy, match=f"pid {os.getpid()}"):
            tr.train(_config(2), tmp_path, progress=False)
        assert not (tmp_path / "config.json").exists()
    tr.train(_config(2), tmp_path, progress=False)  # released: the run goes
    assert load_checkpoint(tmp_path / "model.pt")["step"] == 2


def _holder(path: Path, pid: int, proc: subprocess.Popen, timeout: float = 120) -> None:
    """Wait until process ``pid`` holds the lock of ``path`` (its pid in the lock file)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        with_pid = (path / LOCK).exists() and (path / LOCK).read_text().startswith(f"{pid} ")
        if with_pid and (path / "config.json").exists():
            return
        time.sleep(0.05)
    raise AssertionError(f"pid {pid} never held {path}'s lock: {proc.poll()}")


def test_a_lock_left_by_a_killed_process_is_taken_over_with_a_note(tmp_path, capsys):
    script = "import sys, time\nfrom bandprec.training.runlock import RunLock\nlock = RunLock(sys.argv[1], 'train')\n" \
             "lock.acquire()\nprint('locked', flush=True)\ntime.sleep(120)\n"
    proc = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "locked\n"
        with pytest.raises(RunDirBusy, match=f"pid {proc.pid}, train"):
            RunLock(tmp_path, "train").acquire()
    finally:
        proc.kill()
        proc.communicate()
    lock = RunLock(tmp_path, "train")
    lock.acquire()
    assert f"the last train process there (pid {proc.pid}) ended without releasing" in capsys.readouterr().err
    assert (tmp_path / LOCK).read_text() == f"{os.getpid()} train\n"
    lock.release()
    assert (tmp_path / LOCK).read_text() == ""
    RunLock(tmp_path, "train").acquire()  # released cleanly: no note
    assert capsys.readouterr().err == ""


def test_a_second_train_on_the_same_out_is_refused_and_a_kill_leaves_the_run_resumable(tmp_path):
    """Two runs on one --out both trained: the log had every step twice, config.json described the other's model."""
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, str(CLI), "train", "toy", "--out", str(run), "--steps", "40", "--quiet"],
                            env={**os.environ, "FAULT_STEP_SLEEP": "0.1"}, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        _holder(run, proc.pid, proc)
        for args in (["train", "toy", "--out", str(run), "--steps", "20", "--seed", "1", "--quiet"],
                     ["train", "toy", "--out", str(run), "--resume", "--quiet"], ["eval", str(run)]):
            code, _, err = run_here(args)
            assert code == 2 and len(err.splitlines()) == 1, err
            assert f"{run} is in use by another bandprec process (pid {proc.pid}, train)" in err, err
    finally:
        proc.kill()
        proc.communicate()
    assert json.loads((run / "config.json").read_text())["seed"] == 0
    code, _, err = run_here(["train", "toy", "--out", str(run), "--resume", "--quiet"])
    assert code == 0 and f"(pid {proc.pid}) ended without releasing its lock" in err, err
    assert load_checkpoint(run / "model.pt")["step"] == 40


def _children(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry))
    return found


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except OSError:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_sweep_leaves_no_worker_and_runs_again(tmp_path):
    """``kill -9`` of ``bandprec sweep`` left its worker training, which started the next queued run and then
    blocked forever; the sweep run again raced it."""
    script = tmp_path / "sweep_cli.py"
    script.write_text(
        f"import sys\nsys.path.insert(0, {str(TESTS)!r})\nimport bandprec\nfrom _slow_toy import SlowToy\n"
        "bandprec.register_task('slow', SlowToy)\nif __name__ == '__main__':\n"
        "    from bandprec.cli import main\n    sys.exit(main(sys.argv[1:]))\n"
    )
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps({"base": {"steps": 40, "checkpoint_every": 5}, "grid": {"lr": [1e-4, 2e-4]}}))
    out = tmp_path / "sweep"
    command = [sys.executable, str(script), "sweep", "slow", "--config", str(grid), "--out", str(out), "--no-eval"]
    proc = subprocess.Popen(command, env={**os.environ, "SLOW_TOY_SLEEP": "0.2"}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    first = out / "000_lr=0.0001"
    try:
        deadline = time.monotonic() + 180
        while not ((first / "log.csv").exists() and (first / "log.csv").read_text().count("\n") >= 2):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        workers = _children(proc.pid)
        holder = int((first / LOCK).read_text().split()[0])
        assert holder in workers, (holder, workers)
    finally:
        proc.kill()
        proc.communicate()
    deadline = time.monotonic() + 30
    while not all(_gone(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert all(_gone(pid) for pid in workers), [pid for pid in workers if not _gone(pid)]
    again = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    table = (out / "sweep.csv").read_text().splitlines()
    assert [line.split(",")[2:4] for line in table[1:]] == [["done", "40"], ["done", "40"]], table


def test_a_second_sweep_on_the_same_directory_is_refused(tmp_path):
    from bandprec.training.sweep import sweep

    with RunLock(tmp_path, "sweep"), pytest.raises(RunDirBusy, match=f"pid {os.getpid()}, sweep"):
        sweep("toy", {"steps": 1}, {"lr": [1e-4]}, tmp_path, report=lambda line: None)
    assert not (tmp_path / "sweep.csv").exists()


# -- resume, the printed command -------------------------------------------------------------------------------------


class OtherToy(Toy):
    description = "the toy task under another name"


def test_resume_refuses_a_run_of_another_task(tmp_path):
    bandprec.register_task("other_toy", OtherToy)
    run = tmp_path / "run"
    tr.train(_config(2), run, progress=False)
    before = (run / "config.json").read_text()
    code, _, err = run_here(["train", "other_toy", "--out", str(run), "--steps", "4", "--resume", "--quiet"])
    assert code == 2 and f"{run} holds a run of task 'toy', not 'other_toy'" in err, err
    with pytest.raises(CheckpointError, match="holds a run of task 'toy', not 'other_toy'"):
        tr.train(tr.resolve_config({"task": "other_toy", "steps": 4}), run, resume=True, progress=False)
    assert (run / "config.json").read_text() == before and load_checkpoint(run / "model.pt")["step"] == 2


def test_the_continue_line_is_shell_quoted(tmp_path, monkeypatch):
    run = tmp_path / "int dir; rm -rf x"
    real = tr.train

    def stopped(config, run_dir, **kwargs):
        result = real(config, run_dir, **kwargs)
        return tr.RunResult(result.run_dir, result.task, result.model, 1, result.schedule, interrupted=True)

    monkeypatch.setattr(tr, "train", stopped)
    code, out, _ = run_here(["train", "toy", "--out", str(run), "--steps", "2", "--quiet"])
    assert code == 130
    line = next(line for line in out.splitlines() if "continue with: " in line)
    command = line.split("continue with: ", 1)[1]
    assert shlex.split(command) == ["bandprec", "train", "toy", "--out", str(run), "--resume"], command

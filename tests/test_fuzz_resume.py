"""Kill and resume (issue 15): a hypothesis state machine trains the toy task with the ``bandprec`` command, kills it
hard at a random moment, resumes it, evaluates it, and checks after every step what a run directory promises.

The kills are real: the command runs in a subprocess (tests/_toy_cli.py, the toy task registered) and gets a
SIGKILL after a random delay, right after a random step, or in the middle of a random write to one of its files
(part of the data on disk, as where a buffer was flushed in part); or a SIGINT, the graceful stop. A run may be
resumed with fewer steps than the example's (``changes`` in config.json records each). The checks:

* ``checkpoint.pt`` always loads (checksum, finite weights), and holds exactly the uninterrupted run's state of
  its step; so does ``model.pt``;
* every complete row of ``log.csv`` is the uninterrupted run's row of its step, every step appears exactly once,
  in order, and no row up to the checkpoint is ever lost;
* ``config.json`` records exactly the changes of the resumes that wrote it;
* ``bandprec eval`` reports the uninterrupted run's metrics of the model on disk, or a one-line error;
* at the end, resumed to all the steps, the run equals an uninterrupted one: log, model bit for bit, config.

Examples per run: the hypothesis profile's (tests/conftest.py: ``ci`` 4, ``fuzz`` 40; ``make fuzz``).
"""

from __future__ import annotations

import contextlib
import copy
import csv
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from unittest import mock

import torch
from _fuzz import examples, run_here
from _toy import Toy
from hypothesis import HealthCheck, event, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, rule

import bandprec
from bandprec.training import train as tr
from bandprec.training.rundir import RunDir, load_checkpoint

WRAPPER = Path(__file__).resolve().with_name("_toy_cli.py")
LONGEST = 24  # steps of an example's run, at most

bandprec.register_task("toy", Toy)  # for the command run in this process (the references, resumes, eval)


def _config(steps: int, every: int) -> tr.TrainConfig:
    return tr.resolve_config({"task": "toy", "steps": steps, "checkpoint_every": every})


def read_log(path: Path) -> tuple[list[dict[str, str]], bool]:
    """The complete rows of a log (without ``time``), and whether an unterminated line (a kill's partial row) ends it."""
    if not path.exists():
        return [], False
    text = path.read_text()
    complete, partial = text[: text.rfind("\n") + 1], not text.endswith("\n") and bool(text)
    rows = list(csv.DictReader(io.StringIO(complete)))
    return [{k: v for k, v in r.items() if k != "time"} for r in rows], partial


def assert_state_equal(actual: dict[str, torch.Tensor], expected: dict[str, torch.Tensor], what: str) -> None:
    assert actual.keys() == expected.keys(), what
    for k in expected:
        assert actual[k].dtype == expected[k].dtype and torch.equal(actual[k], expected[k]), f"{what}: {k} differs"


@dataclass
class Reference:
    """An uninterrupted run: its log rows, its model after every step, its config.json."""

    rows: list[dict[str, str]]
    states: dict[int, dict[str, torch.Tensor]]
    config: dict
    metrics: dict[int, dict[str, float]] = field(default_factory=dict)

    def eval_metrics(self, step: int) -> dict[str, float]:
        if step not in self.metrics:
            task = Toy()
            model = task.build_model()
            model.load_state_dict(self.states[step])
            model.eval()
            self.metrics[step] = task.evaluate(model, task.test_inputs())
        return self.metrics[step]


_references: dict[int, Reference] = {}


def reference(every: int) -> Reference:
    """The uninterrupted run of LONGEST steps (a shorter one is its beginning: the step schedule ignores the length)."""
    if every not in _references:
        states: dict[int, dict[str, torch.Tensor]] = {}
        original = Toy.log_values

        def log_values(self, model):  # called once per step, after it, with the model's new weights
            states[len(states) + 1] = copy.deepcopy(model.state_dict())
            return original(self, model)

        with tempfile.TemporaryDirectory() as tmp, mock.patch.object(Toy, "log_values", log_values):
            run = Path(tmp) / "run"
            tr.train(_config(LONGEST, every), run, progress=False)
            rows, _ = read_log(run / "log.csv")
            config = json.loads((run / "config.json").read_text())
        _references[every] = Reference(rows, states, config)
    return _references[every]




#: how a run is stopped: a signal after a delay (s) from the end of its imports, a SIGKILL right after its N-th step, or
#: a SIGKILL in the middle of its N-th write (early ones more often; a part of it: a fraction, or a few bytes); or a
#: SIGKILL once a second writer (a train, a resume, an eval of the same run directory) was refused while it ran
kills = st.one_of(
    st.tuples(st.just("rival"), st.sampled_from(["train", "resume", "eval"])),
    st.tuples(st.just("signal"), st.floats(0.0, 1.5), st.sampled_from([signal.SIGKILL, signal.SIGKILL, signal.SIGINT])),
    st.tuples(st.just("step"), st.integers(1, LONGEST)),
    st.tuples(
        st.just("write"), st.one_of(st.integers(1, 4), st.integers(1, LONGEST + 12)),
        st.one_of(st.integers(0, 4).map(lambda n: f"b{n}"), st.floats(0.0, 1.0).map(str)),
    ),
)


class KillAndResume(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.tmp = Path(tempfile.mkdtemp(prefix="bandprec-fuzz-resume-"))
        self.run = RunDir(self.tmp / "run")
        self.config_file = self.tmp / "train.json"
        self.ref: Reference | None = None
        self.changes: list[dict] = []  # what config.json's changes must be
        self.trace: list[str] = []  # what happened, for a failure's message
        self.rival: tuple[int, str] | None = None  # a second writer's pid and its outcome (exit code, stderr)

    # -- running ---------------------------------------------------------------------------------------------------

    def _args(self, steps: int, with_config: bool) -> tuple[list[str], bool]:
        resume = self.run.config.is_file()
        args = ["train", "toy", "--out", str(self.run.path), "--steps", str(steps), "--quiet"]
        if resume:
            args.append("--resume")
        if with_config or not resume:
            args += ["--config", str(self.config_file)]
        return args, resume

    def _kill_run(self, args: list[str], kill: tuple, start: int) -> tuple[int, str, str]:
        """``bandprec ARGS`` in a subprocess (that resumes at step ``start``), stopped as ``kill`` says."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("FAULT_")}
        ready = self.tmp / "ready"
        ready.unlink(missing_ok=True)
        env["FAULT_READY"] = str(ready)
        if kill[0] in ("signal", "rival"):
            env["FAULT_STEP_SLEEP"] = "0.03" if kill[0] == "signal" else "0.05"
        elif kill[0] == "step":
            env["FAULT_KILL_STEP"] = str(start + kill[1])
        else:
            env["FAULT_KILL_WRITE"] = f"{kill[1]}:{kill[2]}"
        proc = subprocess.Popen([sys.executable, str(WRAPPER), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=env)
        try:
            if kill[0] == "signal":
                deadline = time.monotonic() + 60
                while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
                    time.sleep(0.01)
                time.sleep(kill[1])
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(kill[2])
            elif kill[0] == "rival":
                self._rival(proc, kill[1])
            out, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        return proc.returncode, out, err

    def _rival(self, proc: subprocess.Popen, which: str) -> None:
        """While ``proc`` trains (it holds the run directory's lock, its config.json is written), a second
        writer in this process: it must be refused at once, naming the directory and ``proc``; then a SIGKILL."""
        self.rival = None
        lock, deadline = self.run.path / ".lock", time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:
            if lock.exists() and lock.read_text().startswith(f"{proc.pid} ") and self.run.config.exists():
                args = {"train": ["train", "toy", "--out", str(self.run.path), "--steps", "3", "--seed", "1", "--quiet"],
                        "resume": ["train", "toy", "--out", str(self.run.path), "--resume", "--quiet"],
                        "eval": ["eval", str(self.run.path)]}[which]
                code, _, err = run_here(args)
                self.rival = (proc.pid, code, err)
                break
            time.sleep(0.01)
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGKILL)

    def _train(self, steps: int, kill: tuple | None, with_config: bool) -> None:
        args, resume = self._args(steps, with_config)
        before = load_checkpoint(self.run.checkpoint)["step"] if self.run.checkpoint.exists() else 0
        saved_steps = json.loads(self.run.config.read_text())["steps"] if resume else None
        if kill is None:
            code, out, err = run_here(args)
            self.trace.append(f"{' '.join(args[4:])}: exit {code}")
            assert code == 0, err
        else:
            code, out, err = self._kill_run(args, kill, before)
            self.trace.append(f"{' '.join(args[4:])}, stopped by {kill}: exit {code}")
            event(f"{'resume' if resume else 'new run'} stopped by {kill[0]}: exit {code}")
            assert "internal error" not in err, err
            if kill[0] == "signal" and kill[2] == signal.SIGINT:  # -2: it landed before main() started or after it ended
                assert code in (0, 130, -signal.SIGINT) and (code == -signal.SIGINT or "Traceback" not in err), err
            else:
                assert code in (0, -signal.SIGKILL) and "Traceback" not in err, f"exit code {code}: {err}"
            if kill[0] == "rival":  # the second writer was refused at once, in one line naming the holder
                event(f"second writer ({kill[1]}) {'met' if self.rival else 'missed'} the run")
                if self.rival is not None:
                    pid, rival_code, rival_err = self.rival
                    assert rival_code == 2 and len(rival_err.splitlines()) == 1, rival_err
                    assert f"{self.run.path} is in use by another bandprec process (pid {pid}" in rival_err, rival_err
        # config.json: written (atomically) once the checkpoint fits, with this resume's change appended
        if self.run.config.exists():
            saved = json.loads(self.run.config.read_text())
            changes = saved.get("changes", [])
            new = [{"step": before, "key": "steps", "old": saved_steps, "new": steps}] if resume and saved_steps != steps else []
            assert changes in (self.changes, self.changes + new), (changes, self.changes, new)
            if saved["steps"] == steps:  # this run's config.json
                assert changes == self.changes + new
            self.changes = changes
        stopped = [line for line in out.splitlines() if line.startswith("stopped at step ")]
        if stopped:  # a graceful stop checkpoints the step it stopped after
            step = int(stopped[0].split()[3].rstrip(";"))
            assert code == 130 and load_checkpoint(self.run.checkpoint)["step"] == step
            assert len(read_log(self.run.log)[0]) == step
        self.check(finished=max(steps, before) if code == 0 else None)  # a run past its steps only writes model.pt

    # -- checking --------------------------------------------------------------------------------------------------

    def check(self, finished: int | None = None) -> None:
        """What a run directory promises after any run or kill; ``finished``: the steps of a run that completed."""
        assert self.ref is not None
        where = "; ".join(self.trace)
        saved = 0
        if self.run.checkpoint.exists():
            data = load_checkpoint(self.run.checkpoint)  # a kill never leaves a damaged checkpoint
            saved = data["step"]
            assert_state_equal(data["model"], self.ref.states[saved], f"checkpoint.pt of step {saved} ({where})")
            assert data["task"] == {"blend": 0.5 * saved}, where
        if self.run.model.exists():
            data = load_checkpoint(self.run.model)
            assert_state_equal(data["model"], self.ref.states[data["step"]], f"model.pt of step {data['step']} ({where})")
        rows, partial = read_log(self.run.log)
        steps = [int(r["step"]) for r in rows]
        assert steps == list(range(1, len(steps) + 1)), f"log.csv steps {steps} ({where})"
        assert len(steps) >= saved, f"log.csv lost rows up to the checkpoint of step {saved}: {steps} ({where})"
        for row in rows:
            assert row == self.ref.rows[int(row["step"]) - 1], f"log.csv row {row['step']} differs ({where})"
        if finished is not None:
            assert not partial and len(steps) == saved == finished, (steps, saved, finished, where)
            assert load_checkpoint(self.run.model)["step"] == finished, where

    # -- the rules -------------------------------------------------------------------------------------------------

    @initialize(every=st.integers(2, 5), kill=kills, shorter=st.integers(0, 6))
    def start(self, every: int, kill: tuple, shorter: int) -> None:
        self.ref = reference(every)
        self.config_file.write_text(json.dumps({"checkpoint_every": every}))
        self._train(LONGEST - shorter, kill, with_config=True)

    @rule(kill=kills, shorter=st.integers(0, 6), with_config=st.booleans())
    def train_and_kill(self, kill: tuple, shorter: int, with_config: bool) -> None:
        self._train(LONGEST - shorter, kill, with_config)

    @rule(shorter=st.integers(0, 6), with_config=st.booleans())
    def resume(self, shorter: int, with_config: bool) -> None:
        self._train(LONGEST - shorter, None, with_config)

    @rule()
    def evaluate(self) -> None:
        code, _, err = run_here(["eval", str(self.run.path)])
        source = self.run.model if self.run.model.exists() else self.run.checkpoint
        if not (self.run.config.exists() and source.exists()):
            assert code == 2 and len(err.strip().splitlines()) == 1 and err.startswith("bandprec: error: "), err
            return
        assert code == 0, err
        metrics = json.loads(self.run.eval.read_text())
        assert metrics == self.ref.eval_metrics(load_checkpoint(source)["step"])

    def teardown(self) -> None:
        try:
            if self.ref is not None:  # resumed to all the steps, the run is the uninterrupted one
                self._train(LONGEST, None, with_config=False)
                rows, partial = read_log(self.run.log)
                assert rows == self.ref.rows and not partial
                assert_state_equal(load_checkpoint(self.run.model)["model"], self.ref.states[LONGEST], "model.pt")
                saved = json.loads(self.run.config.read_text())
                assert saved.pop("changes", []) == self.changes
                assert saved == self.ref.config
        finally:
            shutil.rmtree(self.tmp, ignore_errors=True)


KillAndResume.TestCase.settings = settings(
    max_examples=examples(1), suppress_health_check=[HealthCheck.too_slow], deadline=None
)
test_kill_and_resume = KillAndResume.TestCase


# -- what the state machine found (issue 15): the start of a line that a kill left at the end of log.csv --------------


def test_the_start_of_a_row_left_by_a_kill_is_dropped_on_resume(tmp_path):
    """A kill while a buffer of rows was flushed in part leaves the start of a row, "1" of step 11's: the resume kept
    it as a row of step 1, logged twice."""
    run = tmp_path / "run"
    tr.train(_config(10, 5), run, progress=False)
    (run / "model.pt").unlink()
    with open(run / "log.csv", "a") as fh:
        fh.write("1")
    tr.train(_config(12, 5), run, resume=True, progress=False)
    rows, partial = read_log(run / "log.csv")
    assert rows == reference(5).rows[:12] and not partial


def test_the_start_of_the_header_left_by_a_kill_is_dropped_on_resume(tmp_path):
    """A kill in the first write to the log leaves the start of its header ("step", found as start(every=2,
    kill=('write', 2, 'b4'))): the resume took it for the columns and logged the step alone."""
    run = tmp_path / "run"
    tr.train(_config(2, 5), run, progress=False)  # config.json and a log; no checkpoint of a step before the kill
    (run / "checkpoint.pt").unlink()
    (run / "model.pt").unlink()
    (run / "log.csv").write_text("step")
    tr.train(_config(4, 5), run, resume=True, progress=False)
    rows, partial = read_log(run / "log.csv")
    assert rows == reference(5).rows[:4] and not partial


def test_a_ctrl_c_while_the_command_starts_is_no_traceback(monkeypatch):
    """A SIGINT that landed while ``bandprec`` loaded its plugins' entry points printed a traceback (exit -2)."""
    import bandprec.cli

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(bandprec.cli, "build_parser", interrupted)
    assert run_here(["tasks"]) == (130, "", "bandprec: interrupted\n")

"""Faults around the layer's helper processes (issue 15) and a few input checks of the same code.

An interrupt in the middle of an exchange, a killed or stopped helper, a terminal's Ctrl-C:
afterwards the next backward must equal the single-process one, and nothing may print a
traceback. Also: the bound on ``workers``, q changed in place after the forward, a second
backward, Jacobians of the wrong shape and absurd knot spacings.
"""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _trajectories import DT, D, make_trajectory

import bandprec
import bandprec.layer.workers as workers_mod
from bandprec.layer.backward import Backward
from bandprec.layer.workers import BatchWorkers, WorkerError

POSIX = os.name == "posix"


def _case(seed: int = 3, T: int = 6, bsz: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    traj = [make_trajectory(rng, T, fast=bool(i % 2)) for i in range(bsz)]
    q, s = np.stack([t[0] for t in traj]), np.stack([t[1] for t in traj])
    return q, s, rng.uniform(0.0, 50.0, q.shape), rng.normal(0.0, 20.0, q.shape)


def _total(layer: bandprec.DynamicsLayer, qt: torch.Tensor, st: torch.Tensor, c: np.ndarray, lin: np.ndarray) -> torch.Tensor:
    q_out, losses = layer(qt, st)
    w = torch.arange(1.0, qt.shape[0] + 1.0, dtype=torch.float64)
    dyn = (w * losses["torque"] + 2.0 * losses["torque_limit"] + 5.0 * losses["velocity_limit"]).sum()
    return dyn + (torch.tensor(c) * q_out**2 + torch.tensor(lin) * q_out).sum()


def _grad(layer: bandprec.DynamicsLayer, case: tuple) -> np.ndarray:
    q, s, c, lin = case
    qt = torch.tensor(q, requires_grad=True)
    _total(layer, qt, torch.tensor(s), c, lin).backward()
    return qt.grad.numpy().copy()


def _layer(**kw) -> bandprec.DynamicsLayer:
    kw.setdefault("trust_region", None)
    return bandprec.DynamicsLayer(bandprec.model.robots.ur10(), dt=DT, **kw)


def _reference(case: tuple, **kw) -> np.ndarray:
    return _grad(_layer(**kw), case)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.abs(a - b).max() <= 1e-12 * np.abs(b).max())


@pytest.fixture
def pool_layer():
    """A layer with one helper, warmed up (the helper started); closed afterwards."""
    layer = _layer(workers=1)
    _grad(layer, _case(seed=1))
    yield layer
    for proc in layer._pool._procs:
        if proc is not None and proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
    layer.close()


def _helper(layer: bandprec.DynamicsLayer) -> subprocess.Popen:
    proc = layer._pool._procs[0]
    assert proc is not None and proc.poll() is None
    return proc


# ---------------------------------------------------------------------------------------------
# Interrupts
# ---------------------------------------------------------------------------------------------


def test_an_interrupted_exchange_leaves_no_stale_reply(pool_layer, monkeypatch, capfd):
    """KeyboardInterrupt after the job went out, before its reply was read: the next backward is right."""
    receive, calls = workers_mod._receive, []

    def interrupted(*args, **kwargs):
        if not calls:
            calls.append(1)
            raise KeyboardInterrupt
        return receive(*args, **kwargs)

    monkeypatch.setattr(workers_mod, "_receive", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _grad(pool_layer, _case(seed=2))
    case = _case(seed=3)
    assert _same(_grad(pool_layer, case), _reference(case))
    assert _same(_grad(pool_layer, case), _reference(case))
    pool_layer.close()
    assert "Traceback" not in capfd.readouterr().err


def test_an_interrupt_during_the_callers_own_share(pool_layer, monkeypatch, capfd):
    """KeyboardInterrupt while this process computes its own share and the helper works on its one."""
    run, calls = Backward.run, []

    def interrupted(self, *args, **kwargs):
        if not calls:
            calls.append(1)
            raise KeyboardInterrupt
        return run(self, *args, **kwargs)

    monkeypatch.setattr(Backward, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _grad(pool_layer, _case(seed=2))
    case = _case(seed=4)
    assert _same(_grad(pool_layer, case), _reference(case))
    pool_layer.close()
    assert "Traceback" not in capfd.readouterr().err


_EXIT_SCRIPT = """
import numpy as np, torch, bandprec, bandprec.layer.workers as wm
robot = bandprec.model.robots.ur10()
rng = np.random.default_rng(0)
q0 = rng.uniform(-1, 1, 6)
def case(seed):
    r = np.random.default_rng(seed)
    return q0 + np.cumsum(r.normal(0, 0.01, (3, 8, 6)), axis=1), np.stack([q0, q0])[None].repeat(3, 0)
def grad(layer, seed):
    q, s = case(seed)
    qt = torch.tensor(q, requires_grad=True)
    q_out, losses = layer(qt, torch.tensor(s))
    (sum(l.sum() for l in losses.values()) + (q_out ** 2).sum()).backward()
    return qt.grad.numpy()
layer = bandprec.DynamicsLayer(robot, dt=0.008, workers=1)
grad(layer, 1)
receive, calls = wm._receive, []
def interrupted(*args, **kwargs):
    if not calls:
        calls.append(1)
        raise KeyboardInterrupt
    return receive(*args, **kwargs)
wm._receive = interrupted
try:
    grad(layer, 2)
except KeyboardInterrupt:
    pass
print("difference", np.abs(grad(layer, 3) - grad(bandprec.DynamicsLayer(robot, dt=0.008), 3)).max(), flush=True)
"""


def test_no_helper_traceback_at_exit_after_an_interrupt():
    """A program that was interrupted in an exchange and then ends without close(): quiet helpers."""
    out = subprocess.run([sys.executable, "-c", _EXIT_SCRIPT], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr and "Error" not in out.stderr, out.stderr
    assert float(out.stdout.split()[-1]) == 0.0


@pytest.mark.skipif(not POSIX, reason="POSIX signals")
def test_helpers_ignore_a_terminal_interrupt(pool_layer, capfd):
    """Ctrl-C reaches the whole process group; the parent decides, the helper carries on."""
    os.kill(_helper(pool_layer).pid, signal.SIGINT)
    time.sleep(0.2)
    case = _case(seed=5)
    assert _same(_grad(pool_layer, case), _reference(case))
    pool_layer.close()
    assert "Traceback" not in capfd.readouterr().err


def test_a_helper_fed_a_truncated_message_ends_quietly():
    """The parent died in the middle of a message: the helper ends without a traceback."""
    script = Path(workers_mod.__file__).with_name("_worker.py")
    proc = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdin.write(struct.pack(">QQ", 1, 1000) + b"\x80\x05\x95 half a message")
    proc.stdin.close()
    assert proc.wait(timeout=30) != 0
    err = proc.stderr.read().decode()
    proc.stdout.close()
    proc.stderr.close()
    assert "Traceback" not in err, err


# ---------------------------------------------------------------------------------------------
# Killed and stopped helpers
# ---------------------------------------------------------------------------------------------


@pytest.mark.skipif(not POSIX, reason="POSIX signals")
def test_a_killed_helper_is_restarted_on_the_next_call(pool_layer):
    proc = _helper(pool_layer)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    case = _case(seed=6)
    assert _same(_grad(pool_layer, case), _reference(case))
    assert _helper(pool_layer).pid != proc.pid


class _Crash:
    """v_t/q̇*, whose Jacobian kills the helper process computing it while ``marker`` exists (once)."""

    name = "crash"
    offsets = (0, 1)

    def __init__(self, marker: str) -> None:
        self.marker, self.parent = marker, os.getpid()

    def residual(self, ctx):
        return ctx.velocity() / ctx.robot.max_velocity

    def jacobian(self, ctx):
        if os.getpid() != self.parent and os.path.exists(self.marker):
            os.remove(self.marker)
            os.kill(os.getpid(), signal.SIGKILL)
        return bandprec.RowScaled(np.broadcast_to(1.0 / ctx.robot.max_velocity, ctx.velocity().shape), ctx.difference_jacobian())


@pytest.mark.skipif(not POSIX, reason="POSIX signals")
def test_a_helper_killed_during_a_job_fails_that_call_only(tmp_path):
    marker = tmp_path / "crash"
    terms = [*bandprec.default_residuals(), _Crash(str(marker))]
    layer = _layer(workers=1, residuals=terms)
    try:
        _grad(layer, _case(seed=1))
        marker.touch()
        with pytest.raises(WorkerError, match=r"helper 0 .*exit code -9"):
            _grad(layer, _case(seed=2))
        assert not marker.exists()
        case = _case(seed=7)
        assert _same(_grad(layer, case), _reference(case, residuals=terms))
    finally:
        layer.close()


@pytest.mark.skipif(not POSIX, reason="POSIX signals")
def test_a_stopped_helper_times_out_and_is_replaced(pool_layer, monkeypatch):
    proc = _helper(pool_layer)
    watchdog = threading.Timer(30.0, lambda: proc.poll() is None and os.kill(proc.pid, signal.SIGKILL))
    watchdog.start()  # without a timeout the call would hang: end it after a while
    try:
        os.kill(proc.pid, signal.SIGSTOP)
        monkeypatch.setattr(workers_mod, "TIMEOUT", 1.0, raising=False)
        start = time.monotonic()
        with pytest.raises(WorkerError, match=r"helper 0 .*no reply within 1 s"):
            _grad(pool_layer, _case(seed=2))
        assert time.monotonic() - start < 10.0
        monkeypatch.setattr(workers_mod, "TIMEOUT", 600.0)  # the replacement's start takes seconds
        case = _case(seed=8)
        assert _same(_grad(pool_layer, case), _reference(case))
        assert proc.wait(timeout=5) == -signal.SIGKILL
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
            proc.kill()
            proc.wait()


@pytest.mark.skipif(not POSIX, reason="POSIX signals")
def test_a_stopped_helper_does_not_block_a_large_send():
    """A job larger than the pipe's buffer sent to a stopped helper: the send times out too."""
    pool = BatchWorkers(len, 1, timeout=1.0)
    try:
        pool.submit(0, b"x")
        assert pool.result(0) == 1
        proc = pool._procs[0]
        os.kill(proc.pid, signal.SIGSTOP)
        start = time.monotonic()
        with pytest.raises(WorkerError, match=r"helper 0 .*within 1 s"):
            pool.submit(0, b"x" * (4 << 20))
            pool.result(0)
        assert time.monotonic() - start < 10.0
        pool.submit(0, b"x" * (4 << 20))
        assert pool.result(0) == 4 << 20
    finally:
        for p in pool._procs:
            if p is not None and p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
        pool.close()


def test_a_reply_that_came_while_the_caller_worked_past_the_timeout_is_read():
    """The timeout is for a helper that does not answer, not for a caller busy with its own share."""
    pool = BatchWorkers(len, 1, timeout=0.5)
    try:
        pool.submit(0, b"abc")
        time.sleep(1.0)
        assert pool.result(0) == 3
    finally:
        pool.close()


def test_the_pool_after_an_interrupted_send_and_close():
    """close() after an interrupted exchange ends the helpers at once; a later call starts afresh."""
    pool = BatchWorkers(len, 2)
    try:
        pool.submit(0, b"ab")
        pool.submit(1, b"abc")
        assert pool.result(1) == 3  # helper 0's reply is left unread, as after an interrupt
        start = time.monotonic()
        pool.close()
        assert time.monotonic() - start < 3.0
        pool.submit(0, b"abcd")
        assert pool.result(0) == 4
        pool.submit(0, b"a")  # a reply left unread again: the next job must not get it
        pool.submit(0, b"abcde")
        assert pool.result(0) == 5
    finally:
        pool.close()


# ---------------------------------------------------------------------------------------------
# Arguments and the saved state
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("workers", [10**6, 100000, float("inf"), "2", None])
def test_workers_is_bounded(workers):
    with pytest.raises(ValueError, match=r"workers must be a non-negative integer in \[0, \d+\].*got"):
        _layer(workers=workers)
    if isinstance(workers, int):
        with pytest.raises(ValueError, match=rf"workers must be a positive integer in \[1, \d+\].*got {workers}"):
            BatchWorkers(len, workers)


@pytest.mark.parametrize("workers", [0, 1])
def test_q_changed_in_place_after_the_forward(workers):
    """The forward keeps its own copy: the same gradient as without the change, in either path."""
    q, s, c, lin = case = _case(seed=9)
    reference = _reference(case, trust_region=bandprec.TrustRegion())
    layer = _layer(workers=workers, trust_region=bandprec.TrustRegion())
    try:
        qt, st = torch.tensor(q, requires_grad=True), torch.tensor(s)
        total = _total(layer, qt, st, c, lin)
        with torch.no_grad():
            qt.add_(0.05)
            st.add_(0.05)
        total.backward()
    finally:
        layer.close()
    assert _same(qt.grad.numpy(), reference)


@pytest.mark.parametrize("workers", [0, 1])
@pytest.mark.parametrize("trust_region", [None, bandprec.TrustRegion()])
def test_a_second_backward_gives_the_same_gradient(workers, trust_region):
    q, s, c, lin = case = _case(seed=10)
    layer = _layer(workers=workers, trust_region=trust_region)
    try:
        qt = torch.tensor(q, requires_grad=True)
        total = _total(layer, qt, torch.tensor(s), c, lin)
        (first,) = torch.autograd.grad(total, qt, retain_graph=True)
        (second,) = torch.autograd.grad(total, qt)
    finally:
        layer.close()
    assert torch.equal(first, second)
    assert _same(first.numpy(), _reference(case, trust_region=trust_region))


class _ShapedJacobian:
    """v_t/q̇* with a Jacobian of a given (wrong) shape."""

    name = "shaped"
    offsets = (0, 1)

    def __init__(self, make) -> None:
        self.make = make

    def residual(self, ctx):
        return ctx.velocity() / ctx.robot.max_velocity

    def jacobian(self, ctx):
        return self.make(ctx)


def _velocity_jacobian(ctx):
    return ctx.difference_jacobian() / ctx.robot.max_velocity[:, None, None]  # [1, 1, D, 2, D]


_BASE = r"\[2, 7, 6, 2, 6\]"


@pytest.mark.parametrize(
    "make, given, expected",
    [
        (lambda ctx: np.ones((ctx.batch, ctx.knots, 1, 2, D)), r"\(2, 7, 1, 2, 6\)", _BASE),
        (lambda ctx: np.ones((2, D)), r"\(2, 6\)", _BASE),
        (lambda ctx: 1.0, r"\(\)", _BASE),
        (lambda ctx: np.ones((ctx.batch, ctx.knots, D, 2)), r"\(2, 7, 6, 2\)", _BASE),
        (lambda ctx: np.ones((ctx.batch, ctx.knots, D, 3, D)), r"\(2, 7, 6, 3, 6\)", _BASE),
        (lambda ctx: np.ones((3, ctx.knots, D, 2, D)), r"\(3, 7, 6, 2, 6\)", _BASE),
        (
            lambda ctx: bandprec.RowScaled(np.ones((ctx.batch, ctx.knots, D)), np.ones((1, 1, 1, 2, D))),
            r"\(1, 1, 1, 2, 6\)",
            _BASE,
        ),
        (lambda ctx: bandprec.RowScaled(np.ones((ctx.batch, ctx.knots)), _velocity_jacobian(ctx)), r"\(2, 7\)", r"\[2, 7, 6\]"),
    ],
)
def test_a_jacobian_of_the_wrong_shape_is_refused(make, given, expected):
    q, s, _, _ = _case(seed=11, bsz=2)
    layer = _layer(residuals=[_ShapedJacobian(make)])
    q_out, losses = layer(torch.tensor(q, requires_grad=True), torch.tensor(s))
    with pytest.raises(ValueError, match=rf"residual 'shaped'.*shape {given}, expected {expected}"):
        losses["shaped"].sum().backward()


def test_a_jacobian_that_broadcasts_over_batch_and_knots_is_accepted():
    q, s, _, _ = _case(seed=11, bsz=2)
    layer = _layer(residuals=[_ShapedJacobian(_velocity_jacobian)])
    qt = torch.tensor(q, requires_grad=True)
    _, losses = layer(qt, torch.tensor(s))
    losses["shaped"].sum().backward()
    assert torch.isfinite(qt.grad).all()


@pytest.mark.parametrize("dt", [1e300, 1e-300, 1e4, 1e-7, float("inf"), True])
def test_dt_is_bounded(dt):
    with pytest.raises(ValueError, match=r"dt must be a positive number of seconds in \[1e-06, 1000\]"):
        bandprec.DynamicsLayer(bandprec.model.robots.ur10(), dt=dt)
    with pytest.raises(ValueError, match=r"dt must be a positive number of seconds in \[1e-06, 1000\]"):
        bandprec.solve(bandprec.model.robots.ur10(), np.zeros((1, 3, D)), np.zeros((1, D)), dt=dt)


@pytest.mark.parametrize("dt", [1e-6, 1e3])
def test_dt_at_its_bounds_works(dt):
    layer = bandprec.DynamicsLayer(bandprec.model.robots.ur10(), dt=dt)
    qt = torch.zeros(1, 3, D, dtype=torch.float64, requires_grad=True)
    with torch.no_grad():
        qt[:, :, 0] = torch.tensor([1e-3, 2e-3, 3e-3])
    q_out, losses = layer(qt, torch.zeros(1, D, dtype=torch.float64))
    (sum(v.sum() for v in losses.values()) + q_out.sum()).backward()
    assert torch.isfinite(qt.grad).all()

"""The compiled kernels (bandprec._native.kernels) against the Python reference path, their threads and the GIL."""

from __future__ import annotations

import pickle
import threading
import time

import numpy as np
import pytest
import torch
from _strategies import arrays
from hypothesis import given, settings
from hypothesis import strategies as st

import bandprec
from bandprec._native import kernels
from bandprec.model import dynamics, robots

ROBOTS = {"ur10": robots.ur10(), "panda": robots.panda()}


def test_the_extension_is_built_and_used():
    """A normal install builds bandprec._native._kernels, and the dynamics take the compiled path by default."""
    assert kernels.available(), kernels.why_unavailable()
    if kernels.mode() != "python":
        for robot in ROBOTS.values():
            assert kernels.use_compiled(robot)


def both_paths(monkeypatch, robot, fn):
    """``fn()`` on the compiled path and on the Python reference path (BANDPREC_KERNELS=python)."""
    monkeypatch.setenv("BANDPREC_KERNELS", "compiled")
    compiled = fn()
    monkeypatch.setenv("BANDPREC_KERNELS", "python")
    assert not kernels.use_compiled(robot)
    reference = fn()
    monkeypatch.delenv("BANDPREC_KERNELS")
    return compiled, reference


def assert_close(got: np.ndarray, want: np.ndarray) -> None:
    """Equal to 1e-12 of the array's scale (they are bit-identical on the machines tested)."""
    scale = max(1.0, float(np.max(np.abs(want))))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * scale)


@st.composite
def states(draw, dof: int):
    """(q, v, a) [n, D] each, n in 1..40, entries in ±3 times a scale of 0.1, 1 or 10 (one array drawn), and
    the coefficients [3, 3] of a torque Jacobian at the scales of 1, 1/Δt, 1/Δt²."""
    n, scale = draw(st.integers(1, 40)), draw(st.sampled_from([0.1, 1, 10]))
    q, v, a = scale * draw(arrays((3, n, dof)))
    return q, v, a, draw(arrays((3, 3))) * [[1.0], [1e2], [1e4]]


@pytest.mark.parametrize("name", sorted(ROBOTS))
@settings(max_examples=25, deadline=None)
@given(data=st.data(), threads=st.integers(1, 4))
def test_compiled_matches_python(name, data, threads):
    robot = ROBOTS[name]
    q, v, a, coef = data.draw(states(robot.dof))
    n = len(q)
    with pytest.MonkeyPatch.context() as mp:
        tau = both_paths(mp, robot, lambda: dynamics.torque(robot, q, v, a, threads=threads))
        der = both_paths(mp, robot, lambda: dynamics.torque_derivatives(robot, q, v, a, threads=threads))
        jac = both_paths(mp, robot, lambda: dynamics.torque_jacobian(robot, q, v, a, coef, threads=threads))
    assert tau[0].shape == (n, robot.dof) and der[0].shape == (n, 3, robot.dof, robot.dof)
    assert jac[0].shape == (n, robot.dof, 3, robot.dof)
    assert_close(*tau)
    assert_close(*der)
    assert_close(*jac)


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_layer_gradients_agree_on_both_paths(monkeypatch, name):
    """The whole layer, forward and backward, gives the same losses and steps on either path."""
    robot = ROBOTS[name]
    rng = np.random.default_rng(3)
    start = rng.uniform(-1, 1, (3, robot.dof))
    q_np = start[:, None] + np.cumsum(rng.normal(0, 0.002, (3, 30, robot.dof)), axis=1)
    layer = bandprec.DynamicsLayer(robot, dt=0.008)

    def run():
        q = torch.tensor(q_np, requires_grad=True)
        q_out, losses = layer(q, torch.tensor(start))
        total = sum(losses.values()).sum() + 10 * q_out[:, -1].square().sum()
        total.backward()
        return np.concatenate([np.stack([v.detach().numpy() for v in losses.values()]).ravel(), q.grad.numpy().ravel()])

    assert_close(*both_paths(monkeypatch, robot, run))


def _kernel_call(kind: str):
    """One call of ≈ 0.1–0.3 s of a kind of compiled kernel (dynamics, band assembly, task kinematics)."""
    robot = ROBOTS["ur10"]
    rng = np.random.default_rng(0)
    n = 40_000
    q, v, a = (rng.standard_normal((n, 6)) for _ in range(3))
    if kind == "dynamics":
        k = kernels.kernel(robot)
        return lambda: k.rnea_derivatives(q, v, a, np.empty((n, 3, 6, 6)), 1)
    if kind == "band":
        blocks, weights = rng.standard_normal((40, 2000, 6, 3, 6)), rng.uniform(0, 1, (40, 2000, 6))
        return lambda: kernels.band_kernels().gauss_newton(blocks, weights, -2, np.zeros((40, 1999 * 6, 18)), 1)
    kin = bandprec.Kinematics(robot)._compiled(torch.zeros(1, 6, dtype=torch.float64))
    return lambda: kin.placement(q, [0, 1, 2], np.empty((n, 3, 3)), np.empty((n, 3, 3, 3)), np.empty((n, 3, 6, 6)), 1)


@pytest.mark.parametrize("kind", ["dynamics", "band", "kinematics"])
def test_kernel_releases_the_gil(kind):
    """Two Python threads in a kernel at once: their calls overlap in time (the GIL is released inside)."""
    call_kernel = _kernel_call(kind)
    spans: list[tuple[float, float]] = []

    def call() -> None:
        t0 = time.perf_counter()
        call_kernel()
        spans.append((t0, time.perf_counter()))

    workers = [threading.Thread(target=call) for _ in range(2)]
    for w in workers:
        w.start()
    ticks = []
    while any(w.is_alive() for w in workers):  # this thread runs Python code while the kernels work
        ticks.append(time.perf_counter())
        time.sleep(0.001)
    for w in workers:
        w.join()
    (s0, e0), (s1, e1) = spans
    overlap = min(e0, e1) - max(s0, s1)
    assert overlap > 0.5 * min(e0 - s0, e1 - s1), spans
    inside = [t for t in ticks if s0 + 0.25 * (e0 - s0) < t < e0 - 0.25 * (e0 - s0)]
    assert inside, "the main thread did not run while a kernel call was in progress"


def test_thread_counts_and_errors(monkeypatch):
    robot = ROBOTS["ur10"]
    q = np.zeros((5, 6))
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        dynamics.torque_derivatives(robot, q, q, q, threads=0)
    monkeypatch.setenv("BANDPREC_THREADS", "3")
    assert dynamics.default_threads() == 3
    monkeypatch.setenv("BANDPREC_KERNELS", "fast")
    with pytest.raises(ValueError, match="BANDPREC_KERNELS must be"):
        kernels.kernel(robot)
    monkeypatch.delenv("BANDPREC_KERNELS")
    k = kernels.kernel(robot)
    with pytest.raises(ValueError, match="out must have shape"):
        k.rnea_derivatives(q, q, q, np.empty((5, 6, 6)), 1)
    with pytest.raises(ValueError, match="C-contiguous float64"):
        k.rnea(q, q, q, np.empty((6, 5)).T, 1)
    with pytest.raises(ValueError, match="v must have shape"):
        k.rnea(q, q[:4], q, np.empty((5, 6)), 1)
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        k.rnea(q, q, q, np.empty((5, 6)), 0)
    for n in (0, 1, 3):  # fewer states than threads, and none
        out = np.empty((n, 6))
        k.rnea(q[:n], q[:n], q[:n], out, 4)


def test_unusable_kernels(monkeypatch):
    """A robot the kernels cannot model falls back to Python; BANDPREC_KERNELS=compiled then says why."""
    robot = robots.ur10()
    robot._kernel = "joint 'x' has the type JointModelSpherical, which the compiled kernels do not support"
    assert kernels.kernel(robot) is None
    monkeypatch.setenv("BANDPREC_KERNELS", "compiled")
    with pytest.raises(kernels.KernelError, match="JointModelSpherical"):
        kernels.kernel(robot)


def test_robot_pickles_without_its_kernel():
    robot = robots.ur10()
    assert kernels.kernel(robot) is not None or kernels.mode() == "python"
    again = pickle.loads(pickle.dumps(robot))
    assert "_kernel" not in again.__dict__
    q = np.full((2, 6), 0.3)
    np.testing.assert_array_equal(dynamics.torque(again, q, q, q), dynamics.torque(robot, q, q, q))


def test_without_the_extension(monkeypatch):
    """An install without the extension (no compiler) runs the Python path; BANDPREC_KERNELS=compiled says why."""
    monkeypatch.setattr(kernels, "_kernels", None)
    monkeypatch.setattr(kernels, "_IMPORT_ERROR", "bandprec._native._kernels could not be imported (No module named x)")
    robot = robots.ur10()
    assert not kernels.available() and not kernels.use_compiled(robot)
    q = np.full((3, 6), 0.2)
    assert_close(dynamics.torque(robot, q, q, q), dynamics.torque(ROBOTS["ur10"], q, q, q))
    monkeypatch.setenv("BANDPREC_KERNELS", "compiled")
    with pytest.raises(kernels.KernelError, match="could not be imported"):
        dynamics.torque_derivatives(robot, q, q, q)

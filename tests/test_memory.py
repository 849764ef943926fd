"""bandprec._native.memory: freed memory stays with the process, so a backward does not fault its arrays in again.

    .venv/bin/python tests/test_memory.py     # prints the faults and time per backward, with and without
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from bandprec._native import memory

SCRIPT = """
import resource, sys, time, numpy as np, torch, bandprec
from bandprec.model import robots
if sys.argv[1] == "keep":
    assert bandprec.keep_freed_memory()
robot = robots.ur10()
rng = np.random.default_rng(0)
q = torch.tensor(0.3 + np.cumsum(rng.normal(0, 0.002, (16, 225, 6)), axis=1), requires_grad=True)
layer = bandprec.DynamicsLayer(robot, dt=0.008)
def step():
    q_out, losses = layer(q, torch.full((16, 6), 0.3, dtype=torch.float64))
    (sum(losses.values()).sum() + 1e-3 * q_out.square().sum()).backward()
for _ in range(3):
    step()
before, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
for _ in range(10):
    step()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10, 1e3 * (time.perf_counter() - t0) / 10)
"""


def faults_and_ms(keep: bool) -> tuple[float, float]:
    """Page faults and ms per forward + backward (B = 16, T = 225, UR10, defaults) in a fresh process, after
    ``bandprec.keep_freed_memory()`` or without it."""
    env = {k: v for k, v in os.environ.items() if k != "BANDPREC_KEEP_MEMORY"}
    out = subprocess.run([sys.executable, "-c", SCRIPT, "keep" if keep else "default"], env=env, capture_output=True,
                         text=True, check=True, timeout=300)
    faults, ms = out.stdout.split()[-2:]
    return float(faults), float(ms)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")
def test_backward_reuses_its_memory():
    """After keep_freed_memory(), a B = 16, T = 225 backward faults in almost no page (≈ 4 300 without: its 3 MB
    arrays, which glibc returns to the OS on every free)."""
    (kept, _), (returned, _) = faults_and_ms(keep=True), faults_and_ms(keep=False)
    assert kept < 300, kept
    assert returned > 1000, returned


def test_can_be_turned_off(monkeypatch):
    if platform.libc_ver()[0] == "glibc":
        assert memory.keep_freed_memory() is True
    monkeypatch.setenv("BANDPREC_KEEP_MEMORY", "0")
    assert memory.keep_freed_memory() is False


if __name__ == "__main__":  # the figures of docs/layer.md ("Memory")
    for label, keep in (("bandprec.keep_freed_memory()", True), ("glibc's defaults", False)):
        faults, ms = faults_and_ms(keep)
        print(f"{label:30s} {faults:6.0f} page faults, {ms:6.1f} ms per forward + backward")

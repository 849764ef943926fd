"""bandprec.memory: freed memory stays with the process, so a backward does not fault its arrays in again."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from bandprec import memory

SCRIPT = """
import resource, numpy as np, torch, bandprec
from bandprec import robots
robot = robots.ur10()
rng = np.random.default_rng(0)
q = torch.tensor(0.3 + np.cumsum(rng.normal(0, 0.002, (16, 225, 6)), axis=1), requires_grad=True)
layer = bandprec.DynamicsLayer(robot, dt=0.008)
def step():
    q_out, losses = layer(q, torch.full((16, 6), 0.3, dtype=torch.float64))
    (sum(losses.values()).sum() + 1e-3 * q_out.square().sum()).backward()
for _ in range(3):
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    step()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 5)
"""


def faults_per_backward(**env: str) -> float:
    out = subprocess.run([sys.executable, "-c", SCRIPT], env={**os.environ, **env}, capture_output=True, text=True,
                         check=True, timeout=300)
    return float(out.stdout.split()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_backward_reuses_its_memory():
    """With the default, a B = 16, T = 225 backward faults in almost no page (≈ 4 500 without: its 3 MB arrays)."""
    kept, returned = faults_per_backward(), faults_per_backward(BANDPREC_KEEP_MEMORY="0")
    assert kept < 300 < 1000 < returned, (kept, returned)


def test_can_be_turned_off(monkeypatch):
    monkeypatch.setenv("BANDPREC_KEEP_MEMORY", "0")
    assert memory.keep_freed_memory() is False

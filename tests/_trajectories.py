"""The paper's UR10 numbers and random test motions, shared by the residual and layer tests.

The numbers (Sec. 5.1) are typed in again rather than imported from bandprec, so that the
tests' references are independent of the code they check.
"""

from __future__ import annotations

import numpy as np

DT = 0.008
D = 6
TAU_MAX = np.array([330.0, 330.0, 150.0, 56.0, 56.0, 56.0])
VEL_MAX = np.deg2rad([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
ARMATURE = np.array([7.0, 7.0, 2.0, 0.62, 0.62, 0.62])
NAMES = ("torque", "torque_limit", "velocity_limit")


def make_trajectory(rng: np.random.Generator, T: int, fast: bool) -> tuple[np.ndarray, np.ndarray]:
    """q [T, D] and q_start [2, D]: a random motion, fast (limits active) or slow (inactive)."""
    q0 = rng.uniform(-np.pi, np.pi, D)
    if fast:
        v = rng.uniform(-1.3, 1.3, D) * VEL_MAX
        acc = rng.normal(0.0, 150.0, (T, D))
    else:
        v = rng.uniform(-0.01, 0.01, D) * VEL_MAX
        acc = rng.normal(0.0, 0.5, (T, D))
    q_start = np.stack([q0 - v * DT, q0])
    q = q0 + np.cumsum(DT * (v + DT * np.cumsum(acc, axis=0)), axis=0)
    return q, q_start

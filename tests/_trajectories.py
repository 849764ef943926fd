"""The paper's UR10 numbers and random test motions, shared by the residual and layer tests.

The numbers (Sec. 5.1) are typed in again rather than imported from bandprec, so that the
tests' references are independent of the code they check.
"""

from __future__ import annotations

import functools

import numpy as np
import pinocchio as pin

from bandprec.model.robots import ur10_urdf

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


@functools.cache
def ref_model() -> tuple[pin.Model, pin.Data]:
    """Pinocchio's UR10 straight from the URDF (no armature: the references add it by hand)."""
    model = pin.buildModelFromUrdf(str(ur10_urdf()))
    assert np.all(model.armature == 0.0)
    return model, model.createData()


def ref_clip(x: np.ndarray, c: float) -> np.ndarray:
    """The limit terms' clip (eqs. 9, 10): max(x − c, 0)/(1 − c)."""
    return np.maximum(x - c, 0.0) / (1.0 - c)


def central_fd(fun, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central differences of a scalar or array function of x: shape fun(x).shape + x.shape."""
    f0 = np.asarray(fun(x))
    out = np.empty(f0.shape + x.shape)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        out[(Ellipsis,) + idx] = (np.asarray(fun(xp)) - np.asarray(fun(xm))) / (2.0 * h)
    return out

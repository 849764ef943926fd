"""Knots → velocities and accelerations, and the boundary knots (eqs. 4–6, Sec. 3).

The free knots are q_1..q_T. The start knots q_{-1}, q_0 are given; q_s := q_{-1} for
s < -1 (at rest before the start) and q_s := q_T for s > T (q_{T+1} = q_T: the robot
stops). A quantity at knot t that depends on the knots t + lo .. t + hi is computed on
a *window*: the array ``[B, T+1, S, D]`` of those knots for t = 0..T, S = hi - lo + 1.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ACCELERATION_COEFFICIENTS",
    "DYNAMICS_OFFSETS",
    "VELOCITY_COEFFICIENTS",
    "acceleration",
    "check_offsets",
    "fold_boundary",
    "velocity",
    "windows",
]

#: The knots that τ_t depends on: q_{t-1}, q_t, q_{t+1}.
DYNAMICS_OFFSETS: tuple[int, ...] = (-1, 0, 1)
#: v_t = (q_{t+1} - q_t)/Δt over DYNAMICS_OFFSETS, times Δt (eq. 5).
VELOCITY_COEFFICIENTS = np.array([0.0, -1.0, 1.0])
#: a_t = (q_{t+1} + q_{t-1} - 2 q_t)/Δt² over DYNAMICS_OFFSETS, times Δt² (eq. 6).
ACCELERATION_COEFFICIENTS = np.array([1.0, -2.0, 1.0])


def check_offsets(offsets: tuple[int, ...]) -> tuple[int, int]:
    """(lo, hi) of a stencil; it must be consecutive knots and contain 0."""
    offs = tuple(int(o) for o in offsets)
    if not offs or offs != tuple(range(offs[0], offs[0] + len(offs))) or not offs[0] <= 0 <= offs[-1]:
        raise ValueError(f"stencil offsets must be consecutive integers that include 0, got {offsets!r}")
    return offs[0], offs[-1]


def windows(q: np.ndarray, q_start: np.ndarray, offsets: tuple[int, ...]) -> np.ndarray:
    """The knots q_{t+o} for t = 0..T and o in ``offsets``: ``[B, T+1, S, D]`` (a read-only view).

    ``q`` is ``[B, T, D]`` (q_1..q_T), ``q_start`` is ``[B, 2, D]`` (q_{-1}, q_0).
    """
    lo, hi = check_offsets(offsets)
    n_before = max(0, -1 - lo)  # knots before q_{-1}
    n_after = hi  # knots after q_T
    parts = [np.repeat(q_start[:, :1], n_before, axis=1), q_start, q, np.repeat(q[:, -1:], n_after, axis=1)]
    ext = np.concatenate(parts, axis=1)  # knots -1 - n_before .. T + hi
    first = -1 - n_before
    ext = ext[:, lo - first :]  # starts at knot lo
    view = np.lib.stride_tricks.sliding_window_view(ext, hi - lo + 1, axis=1)  # [B, T+1, D, S]
    return view.swapaxes(-1, -2)


def velocity(win: np.ndarray, dt: float) -> np.ndarray:
    """v_t = (q_{t+1} - q_t)/Δt from a DYNAMICS_OFFSETS window (eq. 5): ``[B, T+1, D]``."""
    return np.einsum("s,btsd->btd", VELOCITY_COEFFICIENTS / dt, win)


def acceleration(win: np.ndarray, dt: float) -> np.ndarray:
    """a_t = (q_{t+1} + q_{t-1} - 2 q_t)/Δt² from a DYNAMICS_OFFSETS window (eq. 6): ``[B, T+1, D]``."""
    return np.einsum("s,btsd->btd", ACCELERATION_COEFFICIENTS / dt**2, win)


def fold_boundary(
    jac: np.ndarray, offsets: tuple[int, ...], *, start: bool = False
) -> tuple[np.ndarray, np.ndarray | None]:
    """Map a window Jacobian onto the free knots q_1..q_T.

    ``jac`` is ``[B, T+1, m, S, D]``: the derivative of an m-vector at knot t w.r.t. the
    window slot s (knot t + offsets[s]). Returns ``(free, start_jac)``: ``free`` has the
    same shape, with slot s of row t the derivative w.r.t. the free knot t + offsets[s]
    (zero where that knot is a start knot or beyond T: the part for knots beyond T is
    added to the slot of q_T, since q_{T+k} = q_T). ``start_jac`` (``[B, T+1, m, 2, D]``
    w.r.t. q_{-1}, q_0; knots before -1 count as q_{-1}) is given if ``start`` is true.
    """
    lo, hi = check_offsets(offsets)
    n_rows = jac.shape[1]
    t_last = n_rows - 1  # = T
    free = jac.copy()
    start_jac = np.zeros(jac.shape[:3] + (2,) + jac.shape[4:]) if start else None
    for t in range(min(-lo + 1, n_rows)):  # rows that reach a start knot
        for s in range(jac.shape[3]):
            knot = t + lo + s
            if knot <= 0:
                if start_jac is not None:
                    start_jac[:, t, :, 1 if knot == 0 else 0] += jac[:, t, :, s]
                free[:, t, :, s] = 0.0
    for t in range(max(0, t_last - hi + 1), n_rows):  # rows that reach beyond q_T
        s_last = t_last - t - lo  # the slot of q_T
        for s in range(s_last + 1, jac.shape[3]):
            free[:, t, :, s_last] += free[:, t, :, s]
            free[:, t, :, s] = 0.0
    return free, start_jac

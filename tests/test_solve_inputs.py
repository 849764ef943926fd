"""``bandprec.solve``'s inputs and its converged verdict (issue 27, low items).

A target 1.7·10⁶ m away used to be "converged" after 29 steps: f ≈ 3·10¹⁵ falls by ≈ 3·10⁵ a step, a relative
decrease below the tolerance, while the arm was still turning towards it at the trust region's full radius. A
converged sample is now a stationary point: the decrease is small for a step inside the region. NaN in ``data``
(an IndexError deep inside), T = 1 (which the layer refuses) and ``max_iterations=-1`` are refused by name.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.model.robots import ur10

DT = 0.008
KNOTS = 12
Q0 = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0])


def _reach(target, knots: int = KNOTS, **kwargs) -> bandprec.Solution:
    """The paper's penalized problem (its limit terms, no constraints) of a reach to ``target`` at the last knot."""
    kwargs.setdefault("constraints", ())
    terms = bandprec.default_residuals() + [
        bandprec.FramePosition("tool0", name="reach", time="t", target="p", scale=math.sqrt(2.0))
    ]
    data = kwargs.pop("data", {"t": np.array([knots * DT]), "p": np.array([target], dtype=float)})
    return bandprec.solve(ur10(), np.tile(Q0, (1, knots, 1)), Q0[None], dt=DT, residuals=terms,
                          weights={"reach": 1e3}, data=data, **kwargs)


def test_a_target_far_out_of_reach_is_not_converged_while_the_arm_still_moves():
    far = _reach([1.7e6, 0.0, 0.0], max_iterations=60)
    assert not far.converged[0]
    history = np.array(far.history)[:, 0]
    assert far.iterations[0] > 40 and history[-1] < history[-10]  # most of the 60 steps accepted; f still falls


def test_converged_means_stationary_reachable_or_not():
    """A reachable target converges (to a loss the dynamics terms dominate in 0.1 s); one 3 m away (the UR10 reaches
    1.3 m) converges too, with the arm stretched towards it: converged says the solve ended at a stationary point,
    the loss says how good it is."""
    near = _reach([0.9, 0.3, 0.5])
    assert near.converged[0] and near.loss[0] < 0.5 * near.initial_loss[0]
    out_of_reach = _reach([3.0, 0.0, 0.0])
    assert out_of_reach.converged[0] and out_of_reach.loss[0] > 1e3
    assert out_of_reach.iterations[0] < 200


@settings(max_examples=20, deadline=None)
@given(which=st.sampled_from(["t", "p", "q", "q_start"]), where=st.integers(0, 1000),
       value=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_non_finite_inputs_are_refused_by_name(which, where, value):
    q, q_start = np.tile(Q0, (1, KNOTS, 1)), Q0[None].copy()
    data = {"t": np.array([KNOTS * DT]), "p": np.array([[0.9, 0.3, 0.5]])}
    array = {"q": q, "q_start": q_start, **data}[which]
    array.reshape(-1)[where % array.size] = value
    name = which if which in ("q", "q_start") else rf"data\['{which}'\]"
    terms = bandprec.default_residuals() + [bandprec.FramePosition("tool0", name="reach", time="t", target="p")]
    with pytest.raises(ValueError, match=rf"^{name} must be finite; it holds NaN or infinity$"):
        bandprec.solve(ur10(), q, q_start, dt=DT, residuals=terms, data=data)


def test_one_knot_and_a_negative_iteration_count_are_refused():
    with pytest.raises(ValueError, match=r"q needs at least T = 2 knots, as the layer does, got T = 1"):
        _reach([0.9, 0.3, 0.5], knots=1)
    for bad in (-1, 1.5, True, "10", None):
        with pytest.raises(ValueError, match=r"max_iterations must be a whole number ≥ 0"):
            _reach([0.9, 0.3, 0.5], max_iterations=bad)
    for bad in (-1e-3, math.nan, 1.0, "1e-10"):
        with pytest.raises(ValueError, match=r"tolerance must be a number in \[0, 1\)"):
            _reach([0.9, 0.3, 0.5], tolerance=bad)
    none = _reach([0.9, 0.3, 0.5], max_iterations=np.int64(0))  # no step: the initial guess, not converged
    assert none.iterations[0] == 0 and not none.converged[0] and none.loss[0] == none.initial_loss[0]

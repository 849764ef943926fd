"""The DynamicsLayer's backward (eqs. 13-15) against a dense float64 reference, and its input checks.

The reference builds the dense Jacobian of every residual term w.r.t. q_1..q_T
analytically from its own, armature-free Pinocchio UR10 (``computeRNEADerivatives``,
armature added by hand), assembles H = Σ_k w_k J_kᵀJ_k densely and solves
(H + λI) x = Σ_k w_k J_kᵀ r_k + g_task with ``np.linalg.solve``.
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch
from _strategies import arrays, ur10_motions
from _trajectories import ARMATURE, DT, NAMES, TAU_MAX, VEL_MAX, D, central_fd, make_trajectory, ref_clip, ref_model
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import bandprec
from bandprec.model.robots import ur10, ur10_urdf
from bandprec.residuals import ResidualContext, TorqueEffort

C = 0.9
JERK_SCALE = 1e-4
SETTINGS = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
DENSE_TOL = 1e-7


# ---------------------------------------------------------------------------------------------
# Independent dense reference (one sample: q [T, D], q_start [2, D])
# ---------------------------------------------------------------------------------------------


@functools.cache
def robot() -> bandprec.Robot:
    return ur10()


def ref_clip_derivative(x, c=C):
    return np.where(x > c, 1.0 / (1.0 - c), 0.0)


def knot_list(q, q_start, after: int = 1):
    """Knots q_{-1}, q_0, q_1..q_T, then ``after`` copies of q_T: row i is knot i - 1."""
    return np.concatenate([q_start, q] + [q[-1:]] * after, axis=0)


def col(knot: int, T: int) -> int | None:
    """Column block of a knot among the unknowns q_1..q_T (q_{T+k} = q_T; start knots: None)."""
    knot = min(knot, T)
    return None if knot <= 0 else knot - 1


def start_col(knot: int) -> int | None:
    """Column block among (q_{-1}, q_0) (knots before -1 count as q_{-1})."""
    return None if knot > 0 else (1 if knot == 0 else 0)


def stencil_reference(term, q, q_start, dt=DT):
    """Residual [T+1, D] and Jacobian [T+1, D, T+2, D] (knots -1..T) of a linear stencil term
    r_t = scale/Δt³ Σ_s coef_s q_{t+offsets[s]}, with q_s = q_{-1} for s < -1 and q_{T+k} = q_T."""
    T = q.shape[0]
    knots = np.concatenate([q_start, q])  # row i is knot i - 1
    r = np.zeros((T + 1, D))
    jac = np.zeros((T + 1, D, T + 2, D))
    factor = term.scale / dt**3
    for t in range(T + 1):
        for off, cf in zip(term.offsets, term.coefficients):
            knot = min(max(t + off, -1), T)
            r[t] += factor * cf * knots[knot + 1]
            jac[t, :, knot + 1] += factor * cf * np.eye(D)
    return r, jac


class Reference:
    """Residuals and analytic Jacobians (w.r.t. all knots -1..T) of the dynamic loss of one sample."""

    def __init__(self, q: np.ndarray, q_start: np.ndarray, *, dt: float = DT, jerk: bool = False, extra=()) -> None:
        model, data = ref_model()
        T = q.shape[0]
        self.T = T
        ext = knot_list(q, q_start)
        n_rows = T + 1
        self.tau = np.zeros((n_rows, D))
        self.v = np.zeros((n_rows, D))
        dtau = np.zeros((n_rows, D, T + 2, D))  # w.r.t. knots -1..T
        dv = np.zeros((n_rows, D, T + 2, D))
        eye = np.eye(D)
        for t in range(n_rows):
            qm, qt, qp = ext[t], ext[t + 1], ext[t + 2]
            v = (qp - qt) / dt
            a = (qp + qm - 2 * qt) / dt**2
            dq_, dv_, da_ = (np.array(x) for x in pin.computeRNEADerivatives(model, data, qt, v, a))
            self.tau[t] = pin.rnea(model, data, qt, v, a) + ARMATURE * a
            self.v[t] = v
            m = da_ + np.diag(ARMATURE)
            for knot, block in ((t - 1, m / dt**2), (t, dq_ - dv_ / dt - 2 * m / dt**2), (t + 1, dv_ / dt + m / dt**2)):
                dtau[t, :, min(knot, T) + 1] += block
            dv[t, :, t + 1] += -eye / dt
            dv[t, :, min(t + 1, T) + 1] += eye / dt
        x = np.abs(self.tau) / TAU_MAX
        y = np.abs(self.v) / VEL_MAX
        self.x, self.y = x, y
        self.res = {
            "torque": self.tau / TAU_MAX,
            "torque_limit": ref_clip(x, C),
            "velocity_limit": ref_clip(y, C),
        }
        self.jac = {
            "torque": dtau / TAU_MAX[None, :, None, None],
            "torque_limit": (ref_clip_derivative(x) * np.sign(self.tau) / TAU_MAX)[:, :, None, None] * dtau,
            "velocity_limit": (ref_clip_derivative(y) * np.sign(self.v) / VEL_MAX)[:, :, None, None] * dv,
        }
        for term in ([Jerk()] if jerk else []) + list(extra):
            self.res[term.name], self.jac[term.name] = stencil_reference(term, q, q_start, dt)

    def losses(self) -> dict[str, float]:
        return {k: 0.5 * float(np.sum(r**2)) for k, r in self.res.items()}

    def free_jac(self, name: str) -> np.ndarray:
        """[(T+1)·m, T·D]: w.r.t. q_1..q_T."""
        j = self.jac[name][:, :, 2:]
        return j.reshape(-1, self.T * D)

    def start_jac(self, name: str) -> np.ndarray:
        """[(T+1)·m, 2·D]: w.r.t. q_{-1}, q_0."""
        return self.jac[name][:, :, :2].reshape(-1, 2 * D)

    def plain_gradient(self, weights: dict[str, float], task: np.ndarray) -> np.ndarray:
        g = task.reshape(-1).copy()
        for k, w in weights.items():
            g += w * self.free_jac(k).T @ self.res[k].reshape(-1)
        return g.reshape(self.T, D)

    def gradient_scale(self, weights: dict[str, float], task: np.ndarray) -> float:
        """‖|task| + Σ_k w_k |J_k|ᵀ|r_k|‖: the size of the terms that ``plain_gradient`` sums, before they cancel."""
        g = np.abs(task.reshape(-1))
        for k, w in weights.items():
            g = g + w * np.abs(self.free_jac(k)).T @ np.abs(self.res[k].reshape(-1))
        return float(np.linalg.norm(g))

    def hessian(self, weights: dict[str, float]) -> np.ndarray:
        h = np.zeros((self.T * D, self.T * D))
        for k, w in weights.items():
            j = self.free_jac(k)
            h += w * j.T @ j
        return h

    def preconditioned(self, weights: dict[str, float], task: np.ndarray, damping: float = 0.0) -> np.ndarray:
        h = self.hessian(weights) + damping * np.eye(self.T * D)
        return np.linalg.solve(h, self.plain_gradient(weights, task).reshape(-1)).reshape(self.T, D)

    def start_gradient(self, weights: dict[str, float]) -> np.ndarray:
        g = np.zeros(2 * D)
        for k, w in weights.items():
            g += w * self.start_jac(k).T @ self.res[k].reshape(-1)
        return g.reshape(2, D)

    def kink_margin(self) -> float:
        return float(min(np.min(np.abs(self.x - C)), np.min(np.abs(self.y - C))))


def weighted_loss(q, q_start, weights, jerk=False) -> float:
    losses = Reference(q, q_start, jerk=jerk).losses()
    return sum(w * losses[k] for k, w in weights.items())


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@st.composite
def batches(draw, max_batch=3, min_T=3, max_T=10, margin=1e-6, jerk=False):
    """(q [B,T,D], q_start [B,2,D], references, fast flags)."""
    bsz = draw(st.integers(1, max_batch))
    T = draw(st.integers(min_T, max_T))
    flags = [draw(st.booleans()) for _ in range(bsz)]
    motions = draw(ur10_motions(bsz, T, flags))
    qs, starts, refs = [], [], []
    for q, s, fast in zip(*motions, flags):
        ref = Reference(q, s, jerk=jerk)
        assume(ref.kink_margin() > margin)
        active = (ref.res["torque_limit"] > 0).any(), (ref.res["velocity_limit"] > 0).any()
        if fast:
            assume(all(active))
        else:
            assert not any(active)
        qs.append(q)
        starts.append(s)
        refs.append(ref)
    return np.stack(qs), np.stack(starts), refs, flags


weight_values = st.floats(0.05, 20.0)


@st.composite
def weight_sets(draw, bsz, names=NAMES):
    """Per-sample weights; the torque weight is positive (H must be positive definite)."""
    out = []
    for _ in range(bsz):
        w = {"torque": draw(weight_values)}
        for k in names[1:]:
            w[k] = draw(st.one_of(st.just(0.0), weight_values))
        out.append(w)
    return out


def layer_gradient(layer, q, q_start, weights, task_c, task_lin, *, mean=False, start=False):
    """Run the layer with total = Σ_k Σ_b w_k,b L_k,b + Σ (c q² + lin q) (or batch means); return grads."""
    qt = torch.tensor(q, requires_grad=True)
    st_ = torch.tensor(q_start, requires_grad=start)
    q_out, losses = layer(qt, st_)
    total = 0.0
    reduce = (lambda x: x.mean()) if mean else (lambda x: x.sum())
    for k in losses:
        w = torch.tensor([wb.get(k, 0.0) for wb in weights], dtype=torch.float64)
        total = total + reduce(w * losses[k])
    task = (torch.tensor(task_c) * q_out**2 + torch.tensor(task_lin) * q_out).sum(dim=(1, 2))
    total = total + reduce(task)
    total.backward()
    return qt.grad.numpy().copy(), (None if st_.grad is None else st_.grad.numpy().copy())


def task_terms(rng, shape):
    return rng.uniform(0.0, 50.0, shape), rng.normal(0.0, 20.0, shape)


@st.composite
def drawn_task_terms(draw, shape):
    """(c in [0, 50], lin in ±60) of the task loss Σ (c q² + lin q): one array drawn for both."""
    raw = draw(arrays((2, *shape), -1.0, 1.0))
    return 25.0 * (raw[0] + 1.0), 60.0 * raw[1]


def _layer(**kw):
    kw.setdefault("trust_region", None)  # the backward of eq. 15 itself; the step control: test_trust_region.py
    return bandprec.DynamicsLayer(robot(), dt=DT, **kw)


# ---------------------------------------------------------------------------------------------
# The reference's analytic Jacobian is right (so the dense comparisons mean something)
# ---------------------------------------------------------------------------------------------


def test_reference_jacobians_equal_finite_differences():
    rng = np.random.default_rng(2)
    for fast in (True, False):
        for _ in range(50):
            q, s = make_trajectory(rng, 5, fast)
            ref = Reference(q, s, jerk=True)
            if ref.kink_margin() > 2e-3:
                break
        knots = np.concatenate([s, q])
        h = 1e-6
        for name in ("torque", "torque_limit", "velocity_limit", "jerk"):
            fd = np.zeros_like(ref.jac[name])
            for i in range(knots.shape[0]):
                for j in range(D):
                    kp, km = knots.copy(), knots.copy()
                    kp[i, j] += h
                    km[i, j] -= h
                    rp = Reference(kp[2:], kp[:2], jerk=True).res[name]
                    rm = Reference(km[2:], km[:2], jerk=True).res[name]
                    fd[:, :, i, j] = (rp - rm) / (2 * h)
            norm = np.linalg.norm(fd)
            if not fast and name in ("torque_limit", "velocity_limit"):
                assert norm == 0 and np.all(ref.jac[name] == 0)
                continue
            assert norm > 0
            assert np.abs(ref.jac[name] - fd).max() < 1e-6 * norm, name


# ---------------------------------------------------------------------------------------------
# Preconditioned gradient = dense (H + λI)⁻¹ g
# ---------------------------------------------------------------------------------------------


@SETTINGS
@given(data=st.data(), damping=st.sampled_from([0.0, 1.0, 1e3]))
def test_preconditioned_gradient_equals_dense_reference(data, damping):
    q, q_start, refs, flags = data.draw(batches())
    bsz, T, _ = q.shape
    weights = data.draw(weight_sets(bsz))
    c, lin = data.draw(drawn_task_terms(q.shape))
    layer = _layer(damping=damping)
    grad, _ = layer_gradient(layer, q, q_start, weights, c, lin)
    for b in range(bsz):
        task = 2 * c[b] * q[b] + lin[b]
        expected = refs[b].preconditioned(weights[b], task, damping)
        assert rel_err(grad[b], expected) < DENSE_TOL, (b, flags[b], rel_err(grad[b], expected))


def test_dense_reference_sees_active_limits():
    """With active limits the limit weights change the preconditioned gradient (H and g both)."""
    rng = np.random.default_rng(4)
    q, s = make_trajectory(rng, 6, True)
    ref = Reference(q, s)
    c, lin = task_terms(rng, q.shape)
    task = 2 * c * q + lin
    layer = _layer()
    outs = []
    for w in ({"torque": 1.0, "torque_limit": 0.0, "velocity_limit": 0.0},
              {"torque": 1.0, "torque_limit": 10.0, "velocity_limit": 5.0}):
        grad, _ = layer_gradient(layer, q[None], s[None], [w], c[None], lin[None])
        expected = ref.preconditioned(w, task)
        assert rel_err(grad[0], expected) < DENSE_TOL
        outs.append(grad[0])
    assert rel_err(outs[0], outs[1]) > 1e-3


@SETTINGS
@given(data=st.data())
def test_plain_gradient_without_preconditioning(data):
    q, q_start, refs, _ = data.draw(batches())
    weights = data.draw(weight_sets(q.shape[0]))
    c, lin = data.draw(drawn_task_terms(q.shape))
    grad, _ = layer_gradient(_layer(precondition=False), q, q_start, weights, c, lin)
    for b in range(q.shape[0]):
        task = 2 * c[b] * q[b] + lin[b]
        expected = refs[b].plain_gradient(weights[b], task)
        # 1e-10 of the gradient, with a floor of 1e-13 of the terms it sums: at rest (hypothesis draws q ≡ 0) the
        # terms, of order τ/Δt², cancel to a gradient 10⁻⁷ of their size, and both sums round at the terms' scale
        floor = 1e-13 * refs[b].gradient_scale(weights[b], task)
        assert np.linalg.norm(grad[b] - expected) <= 1e-10 * np.linalg.norm(expected) + floor, rel_err(grad[b], expected)


def test_plain_gradient_equals_finite_differences_of_total_loss():
    rng = np.random.default_rng(8)
    for _ in range(50):
        q, s = make_trajectory(rng, 4, True)
        if Reference(q, s).kink_margin() > 2e-3:
            break
    w = {"torque": 0.7, "torque_limit": 3.0, "velocity_limit": 2.0}
    c, lin = task_terms(rng, q.shape)
    grad, _ = layer_gradient(_layer(precondition=False), q[None], s[None], [w], c[None], lin[None])
    fd = central_fd(lambda x: weighted_loss(x, s, w) + float(np.sum(c * x**2 + lin * x)), q)
    assert np.abs(grad[0] - fd).max() < 1e-5 * np.linalg.norm(fd)


# ---------------------------------------------------------------------------------------------
# Batch semantics and scale invariance
# ---------------------------------------------------------------------------------------------


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(data=st.data(), damping=st.sampled_from([0.0, 10.0]))
def test_batch_independence(data, damping):
    q, q_start, refs, _ = data.draw(batches(max_batch=4, max_T=8))
    bsz = q.shape[0]
    weights = data.draw(weight_sets(bsz))
    c, lin = data.draw(drawn_task_terms(q.shape))
    layer = _layer(damping=damping)
    together, _ = layer_gradient(layer, q, q_start, weights, c, lin)
    perm = np.array(data.draw(st.permutations(range(bsz))))
    permuted, _ = layer_gradient(layer, q[perm], q_start[perm], [weights[i] for i in perm], c[perm], lin[perm])
    for b in range(bsz):
        alone, _ = layer_gradient(layer, q[b : b + 1], q_start[b : b + 1], [weights[b]], c[b : b + 1], lin[b : b + 1])
        assert rel_err(together[b], alone[0]) < 1e-10
        assert rel_err(permuted[int(np.where(perm == b)[0][0])], alone[0]) < 1e-10


def test_batch_independence_with_other_samples_around():
    """Sample 0 keeps its gradient next to 0..3 other random samples, at every position."""
    rng = np.random.default_rng(12)
    T = 6
    traj = [make_trajectory(rng, T, fast=bool(i % 2)) for i in range(4)]
    q = np.stack([t[0] for t in traj])
    s = np.stack([t[1] for t in traj])
    w = [{"torque": float(rng.uniform(0.1, 5)), "torque_limit": float(rng.uniform(0, 20)),
          "velocity_limit": float(rng.uniform(0, 20))} for _ in range(4)]
    c, lin = task_terms(rng, q.shape)
    layer = _layer()
    alone, _ = layer_gradient(layer, q[:1], s[:1], w[:1], c[:1], lin[:1])
    expected = Reference(q[0], s[0]).preconditioned(w[0], 2 * c[0] * q[0] + lin[0])
    assert rel_err(alone[0], expected) < DENSE_TOL
    for bsz in range(2, 5):
        others = list(range(1, bsz))
        for pos in range(bsz):
            order = others[:pos] + [0] + others[pos:]
            grad, _ = layer_gradient(layer, q[order], s[order], [w[i] for i in order], c[order], lin[order])
            assert rel_err(grad[pos], alone[0]) < 1e-10, (bsz, pos)


@SETTINGS
@given(data=st.data())
def test_batch_mean_equals_batch_sum(data):
    q, q_start, refs, _ = data.draw(batches(max_batch=4, max_T=8))
    weights = data.draw(weight_sets(q.shape[0]))
    c, lin = data.draw(drawn_task_terms(q.shape))
    layer = _layer()
    summed, _ = layer_gradient(layer, q, q_start, weights, c, lin)
    meaned, _ = layer_gradient(layer, q, q_start, weights, c, lin, mean=True)
    for b in range(q.shape[0]):
        assert rel_err(meaned[b], summed[b]) < 1e-8


def test_batch_mean_with_damping_carries_the_batch_size():
    """With λ > 0 and a batch mean, H_b carries 1/B: the result is (H/B + λI)⁻¹ g/B (docs/design.md)."""
    rng = np.random.default_rng(21)
    bsz, T = 3, 5
    traj = [make_trajectory(rng, T, True) for _ in range(bsz)]
    q, s = np.stack([t[0] for t in traj]), np.stack([t[1] for t in traj])
    w = [{"torque": 1.0, "torque_limit": 2.0, "velocity_limit": 3.0}] * bsz
    c, lin = task_terms(rng, q.shape)
    lam = 50.0
    meaned, _ = layer_gradient(_layer(damping=lam), q, s, w, c, lin, mean=True)
    for b in range(bsz):
        wb = {k: v / bsz for k, v in w[b].items()}
        expected = Reference(q[b], s[b]).preconditioned(wb, (2 * c[b] * q[b] + lin[b]) / bsz, lam)
        assert rel_err(meaned[b], expected) < DENSE_TOL


@SETTINGS
@given(data=st.data(), scale=st.floats(1e-3, 1e3))
def test_scaling_weights_and_task_leaves_gradient_unchanged(data, scale):
    q, q_start, _, _ = data.draw(batches(max_batch=2, max_T=8))
    weights = data.draw(weight_sets(q.shape[0]))
    c, lin = data.draw(drawn_task_terms(q.shape))
    layer = _layer()
    base, _ = layer_gradient(layer, q, q_start, weights, c, lin)
    scaled_w = [{k: scale * v for k, v in wb.items()} for wb in weights]
    scaled, _ = layer_gradient(layer, q, q_start, scaled_w, scale * c, scale * lin)
    for b in range(q.shape[0]):
        assert rel_err(scaled[b], base[b]) < 1e-8


def test_workers_give_the_same_gradients():
    rng = np.random.default_rng(5)
    T, bsz = 6, 4
    traj = [make_trajectory(rng, T, fast=bool(i % 2)) for i in range(bsz)]
    q, s = np.stack([t[0] for t in traj]), np.stack([t[1] for t in traj])
    w = [{"torque": 1.0 + b, "torque_limit": 5.0, "velocity_limit": 2.0 * b} for b in range(bsz)]
    c, lin = task_terms(rng, q.shape)
    for kw in ({}, {"damping": 3.0}, {"start_gradient": "exact"}):
        single, single_s = layer_gradient(_layer(**kw), q, s, w, c, lin, start=True)
        layer = _layer(workers=1, **kw)
        try:
            multi, multi_s = layer_gradient(layer, q, s, w, c, lin, start=True)
            again, _ = layer_gradient(layer, q[:3], s[:3], w[:3], c[:3], lin[:3])  # the helper is reused
        finally:
            layer.close()
        assert np.abs(multi - single).max() <= 1e-12 * np.abs(single).max()
        assert np.abs(again - single[:3]).max() <= 1e-12 * np.abs(single).max()
        if kw.get("start_gradient") == "exact":
            assert np.abs(multi_s - single_s).max() <= 1e-12 * np.abs(single_s).max()
        else:
            assert single_s is None and multi_s is None


# ---------------------------------------------------------------------------------------------
# Start gradient
# ---------------------------------------------------------------------------------------------


def _fast_case(seed, T=5, bsz=2):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < bsz:
        q, s = make_trajectory(rng, T, True)
        if Reference(q, s).kink_margin() > 2e-3:
            out.append((q, s))
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out]), rng


@pytest.mark.parametrize("precondition", [True, False])
def test_exact_start_gradient_two_knot_form(precondition):
    q, s, rng = _fast_case(31)
    w = [{"torque": 1.5, "torque_limit": 4.0, "velocity_limit": 0.5}, {"torque": 0.3, "torque_limit": 0.0,
                                                                          "velocity_limit": 7.0}]
    c, lin = task_terms(rng, q.shape)
    _, gs = layer_gradient(_layer(start_gradient="exact", precondition=precondition), q, s, w, c, lin, start=True)
    assert gs.shape == s.shape
    for b in range(q.shape[0]):
        fd = central_fd(lambda x: weighted_loss(q[b], x, w[b]), s[b])
        assert np.linalg.norm(fd) > 0
        assert np.abs(gs[b] - fd).max() < 1e-5 * np.linalg.norm(fd)
        assert rel_err(gs[b], Reference(q[b], s[b]).start_gradient(w[b])) < 1e-10


def test_exact_start_gradient_rest_form():
    q, s, rng = _fast_case(32)
    rest = s[:, 1]  # [B, D]: q_{-1} = q_0
    rest2 = np.stack([rest, rest], axis=1)
    w = [{"torque": 2.0, "torque_limit": 1.0, "velocity_limit": 3.0}] * 2
    c, lin = task_terms(rng, q.shape)
    grad, gs = layer_gradient(_layer(start_gradient="exact"), q, rest, w, c, lin, start=True)
    assert gs.shape == rest.shape
    for b in range(q.shape[0]):
        fd = central_fd(lambda x: weighted_loss(q[b], np.stack([x, x]), w[b]), rest[b])
        assert np.abs(gs[b] - fd).max() < 1e-5 * np.linalg.norm(fd)
    # and q's gradient is the same as with the explicit two-knot start
    grad2, _ = layer_gradient(_layer(start_gradient="exact"), q, rest2, w, c, lin, start=True)
    np.testing.assert_allclose(grad, grad2, rtol=1e-12, atol=0)


def test_no_start_gradient_by_default():
    q, s, rng = _fast_case(33, bsz=1)
    w = [{"torque": 1.0, "torque_limit": 1.0, "velocity_limit": 1.0}]
    c, lin = task_terms(rng, q.shape)
    grad_none, gs = layer_gradient(_layer(), q, s, w, c, lin, start=True)
    assert gs is None  # no gradient reaches q_start at all (not even zeros), in either start form
    grad_rest, gs_rest = layer_gradient(_layer(), q, s[:, 1], w, c, lin, start=True)
    assert gs_rest is None
    grad_exact, gs_exact = layer_gradient(_layer(start_gradient="exact"), q, s, w, c, lin, start=True)
    assert np.abs(gs_exact).max() > 0
    np.testing.assert_array_equal(grad_none, grad_exact)  # q's gradient does not depend on the option


# ---------------------------------------------------------------------------------------------
# A custom residual term
# ---------------------------------------------------------------------------------------------


class Jerk:
    """(q_{t+2} - 3 q_{t+1} + 3 q_t - q_{t-1})/Δt³ · scale, a smoothness term with a 4-knot stencil.

    ``offsets`` and ``name`` can be changed to shift the stencil (e.g. (-2, -1, 0, 1)).
    """

    coefficients = np.array([-1.0, 3.0, -3.0, 1.0])

    def __init__(self, scale: float = JERK_SCALE, name: str = "jerk", offsets=(-1, 0, 1, 2)) -> None:
        self.scale = scale
        self.name = name
        self.offsets = tuple(offsets)

    def residual(self, ctx):
        win = ctx.window(self.offsets)  # [B, T+1, 4, D]
        return np.einsum("s,btsd->btd", self.coefficients, win) / ctx.dt**3 * self.scale

    def jacobian(self, ctx):
        d = ctx.robot.dof
        block = np.einsum("s,ij->isj", self.coefficients / ctx.dt**3 * self.scale, np.eye(d))  # [D, 4, D]
        return np.broadcast_to(block, (ctx.batch, ctx.knots, d, 4, d))


def test_jerk_term_follows_the_protocol():
    assert isinstance(Jerk(), bandprec.Residual)
    q, s, _ = _fast_case(41, T=4, bsz=1)
    ctx = ResidualContext(robot(), DT, q, s)
    np.testing.assert_allclose(Jerk().residual(ctx)[0], Reference(q[0], s[0], jerk=True).res["jerk"],
                               rtol=1e-9, atol=1e-9)


@SETTINGS
@given(data=st.data(), damping=st.sampled_from([0.0, 5.0]))
def test_custom_jerk_term_in_the_preconditioner(data, damping):
    q, q_start, refs, _ = data.draw(batches(max_batch=2, min_T=2, max_T=8, jerk=True))
    bsz = q.shape[0]
    names = NAMES + ("jerk",)
    weights = data.draw(weight_sets(bsz, names))
    c, lin = data.draw(drawn_task_terms(q.shape))
    layer = _layer(damping=damping, residuals=bandprec.default_residuals() + [Jerk()])
    assert layer.half_bandwidth == 4 * D - 1
    assert layer.names == list(names)
    qt = torch.tensor(q)
    _, losses = layer(qt, torch.tensor(q_start))
    for b in range(bsz):
        assert float(losses["jerk"][b]) == pytest.approx(refs[b].losses()["jerk"], rel=1e-9)
    grad, _ = layer_gradient(layer, q, q_start, weights, c, lin)
    for b in range(bsz):
        expected = refs[b].preconditioned(weights[b], 2 * c[b] * q[b] + lin[b], damping)
        assert rel_err(grad[b], expected) < DENSE_TOL


def test_jerk_term_alone_defines_the_preconditioner():
    """Weight only on the jerk term: H = J_jᵀJ_j is positive definite by itself (it reaches q_T)."""
    q, s, rng = _fast_case(42, T=5, bsz=1)
    c, lin = task_terms(rng, q.shape)
    w = [{"torque": 0.0, "torque_limit": 0.0, "velocity_limit": 0.0, "jerk": 2.0}]
    layer = _layer(residuals=bandprec.default_residuals() + [Jerk()])
    grad, _ = layer_gradient(layer, q, s, w, c, lin)
    expected = Reference(q[0], s[0], jerk=True).preconditioned(w[0], 2 * c[0] * q[0] + lin[0])
    assert rel_err(grad[0], expected) < DENSE_TOL
    assert _layer().half_bandwidth == 3 * D - 1


def test_custom_term_reaching_before_the_start():
    """A stencil (-2, -1, 0, 1): knot -2 is q_{-1} (H, g and the exact start gradient)."""
    back = Jerk(name="back_jerk", offsets=(-2, -1, 0, 1))
    q, s, rng = _fast_case(43, T=5, bsz=2)
    c, lin = task_terms(rng, q.shape)
    w = [{"torque": 0.5, "torque_limit": 2.0, "velocity_limit": 1.0, "back_jerk": 3.0},
         {"torque": 2.0, "torque_limit": 0.0, "velocity_limit": 4.0, "back_jerk": 0.5}]
    for damping in (0.0, 2.0):
        layer = _layer(damping=damping, residuals=bandprec.default_residuals() + [back], start_gradient="exact")
        assert layer.half_bandwidth == 4 * D - 1
        grad, gs = layer_gradient(layer, q, s, w, c, lin, start=True)
        for b in range(2):
            ref = Reference(q[b], s[b], extra=[back])
            # the window really starts at q_{-1} twice in row 0
            np.testing.assert_allclose(
                ref.res["back_jerk"][0], (q[b, 0] - 3 * s[b, 1] + 2 * s[b, 0]) / DT**3 * JERK_SCALE, rtol=1e-9, atol=1e-6)
            assert rel_err(grad[b], ref.preconditioned(w[b], 2 * c[b] * q[b] + lin[b], damping)) < DENSE_TOL
            assert rel_err(gs[b], ref.start_gradient(w[b])) < 1e-10
            fd = central_fd(lambda x: sum(wk * Reference(q[b], x, extra=[back]).losses()[k] for k, wk in w[b].items()),
                            s[b], h=1e-7)
            assert np.abs(gs[b] - fd).max() < 1e-5 * np.linalg.norm(fd)


def test_two_custom_terms_with_different_stencils():
    """Jerk (-1..2) and back-jerk (-2..1) together: the dense reference still matches."""
    terms = [Jerk(), Jerk(name="back_jerk", offsets=(-2, -1, 0, 1))]
    q, s, rng = _fast_case(44, T=6, bsz=1)
    c, lin = task_terms(rng, q.shape)
    w = [{"torque": 1.0, "torque_limit": 1.0, "velocity_limit": 1.0, "jerk": 0.5, "back_jerk": 2.0}]
    layer = _layer(residuals=bandprec.default_residuals() + terms)
    grad, _ = layer_gradient(layer, q, s, w, c, lin)
    ref = Reference(q[0], s[0], extra=terms)
    assert rel_err(grad[0], ref.preconditioned(w[0], 2 * c[0] * q[0] + lin[0])) < DENSE_TOL


def test_more_workers_than_a_small_batch_needs():
    q, s, rng = _fast_case(61, T=4, bsz=2)
    w = [{"torque": 1.0, "torque_limit": 1.0, "velocity_limit": 1.0}] * 2
    c, lin = task_terms(rng, q.shape)
    single, _ = layer_gradient(_layer(), q, s, w, c, lin)
    layer = _layer(workers=2)
    try:
        multi, _ = layer_gradient(layer, q, s, w, c, lin)
    finally:
        layer.close()
    assert np.abs(multi - single).max() <= 1e-12 * np.abs(single).max()


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


def _good(bsz=2, T=4):
    q, s, _ = _fast_case(50, T=T, bsz=bsz)
    return torch.tensor(q), torch.tensor(s)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda q, s: (q[0], s), r"q must have shape \[B, T, 6\]"),
        (lambda q, s: (q[..., :5], s), r"q must have shape \[B, T, 6\].*\[2, 4, 5\]"),
        (lambda q, s: (q[:, :1], s), r"at least T = 2"),
        (lambda q, s: (q.float(), s), r"q must be float64"),
        (lambda q, s: (q, s.float()), r"q_start must be float64"),
        (lambda q, s: (torch.where(torch.arange(4)[None, :, None] == 2, torch.nan, q), s), r"q contains NaN or Inf"),
        (lambda q, s: (q.clone().index_fill_(1, torch.tensor([0]), torch.inf), s), r"q contains NaN or Inf"),
        (lambda q, s: (q, s.clone().index_fill_(1, torch.tensor([0]), torch.nan)), r"q_start contains NaN or Inf"),
        (lambda q, s: (q, s[:, :, 0].clone().fill_(torch.inf)[..., None].expand(2, 2, 6)), r"q_start contains NaN"),
        (lambda q, s: (q, s[:1]), r"q_start must have shape \[2, 2, 6\]"),
        (lambda q, s: (q, s[:, :1]), r"q_start must have shape"),
        (lambda q, s: (q, s[:, :, :5]), r"q_start must have shape"),
        (lambda q, s: (q.numpy(), s), r"q must be a torch.Tensor"),
        (lambda q, s: (q, s.tolist()), r"q_start must be a torch.Tensor"),
    ],
)
def test_bad_inputs(make, match):
    q, s = _good()
    layer = _layer()
    args = make(q, s)
    with pytest.raises(ValueError, match=match):
        layer(*args)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dt": 0.0}, r"dt must be a positive"),
        ({"dt": -0.008}, r"dt must be a positive"),
        ({"dt": float("nan")}, r"dt must be a positive"),
        ({"damping": -1.0}, r"damping must be a non-negative"),
        ({"start_gradient": "foo"}, r"start_gradient must be 'none' or 'exact'.*foo"),
        ({"workers": -1}, r"workers must be a non-negative integer"),
        ({"workers": 1.5}, r"workers must be a non-negative integer"),
        ({"residuals": [TorqueEffort(), TorqueEffort()]}, r"names must be unique"),
        ({"residuals": []}, r"at least one residual term"),
        ({"residuals": [object()]}, r"does not implement bandprec.Residual"),
        ({"torque_limit_fraction": 1.0}, r"torque_limit_fraction must lie in \[0, 1\)"),
        ({"velocity_limit_fraction": -0.1}, r"velocity_limit_fraction must lie in \[0, 1\)"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    kw = {"dt": DT} | kwargs
    with pytest.raises(ValueError, match=match):
        bandprec.DynamicsLayer(robot(), **kw)


def test_bad_robot_argument():
    with pytest.raises(ValueError, match="robot must be a bandprec.Robot"):
        bandprec.DynamicsLayer(ref_model()[0], dt=DT)


def test_negative_weight_is_rejected():
    q, s = _good()
    q.requires_grad_(True)
    _, losses = _layer()(q, s)
    with pytest.raises(ValueError, match=r"negative"):
        (-losses["torque"]).sum().backward()
    q.grad = None
    _, losses = _layer()(q, s)
    with pytest.raises(ValueError, match=r"'velocity_limit' is negative"):
        (losses["torque"].sum() - 1e-3 * losses["velocity_limit"][1]).backward()


def test_non_finite_weight_is_rejected():
    q, s = _good()
    q.requires_grad_(True)
    _, losses = _layer()(q, s)
    with pytest.raises(ValueError, match=r"not finite"):
        (losses["torque"] * torch.tensor([1.0, float("nan")], dtype=torch.float64)).sum().backward()


def test_all_weights_zero_without_damping_is_not_positive_definite():
    q, s = _good()
    q.requires_grad_(True)
    q_out, losses = _layer()(q, s)
    with pytest.raises(bandprec.NotPositiveDefiniteError):
        (q_out**2).sum().backward()
    # one sample with zero weights in a batch is named
    q.grad = None
    q_out, losses = _layer()(q, s)
    with pytest.raises(bandprec.NotPositiveDefiniteError, match="batch element 1 .*every loss weight of this sample is zero"):
        (losses["torque"] * torch.tensor([1.0, 0.0], dtype=torch.float64)).sum().backward()


def test_singular_matrix_reasons_name_the_cause():
    """Under a fixed damping the error says why H is singular: zero weights, or a trajectory far outside the
    robot's range of motion (after a too large step), not "give the torque term a positive weight"."""
    q, s = _good()
    spec = _layer()._spec
    wild = q.detach().numpy().copy()
    wild[1, ::2] += 300.0  # knots alternating by 300 rad: ≈ 37 500 rad/s
    ctx = spec.context(wild, s.detach().numpy())
    weights = np.array([[1.0, 1.0, 5.0], [1.0, 1.0, 5.0]])
    assert "times the velocity limit" in spec.why_singular(ctx, weights, 1)
    assert "trust region" in spec.why_singular(ctx, weights, 1)
    assert "positive damping" in spec.why_singular(ctx, weights, 0)  # a sane trajectory: another cause
    assert "every loss weight of this sample is zero" in spec.why_singular(ctx, np.zeros((2, 3)), 0)
    # and the default trust region gives a finite step for the wild trajectory
    wild_t = torch.tensor(wild, requires_grad=True)
    q_out, losses = bandprec.DynamicsLayer(robot(), dt=DT)(wild_t, s)
    (losses["torque"] + 1e3 * (q_out**2).sum((1, 2))).sum().backward()
    assert torch.isfinite(wild_t.grad).all()


def test_all_weights_zero_with_damping_divides_by_it():
    q, s = _good()
    q.requires_grad_(True)
    q_out, _ = _layer(damping=4.0)(q, s)
    (q_out**2).sum().backward()
    np.testing.assert_allclose(q.grad.numpy(), 2 * q.detach().numpy() / 4.0, rtol=1e-15)


# ---------------------------------------------------------------------------------------------
# Robot errors
# ---------------------------------------------------------------------------------------------


def _limits(**kw):
    base = {"max_torque": TAU_MAX, "max_velocity": VEL_MAX, "armature": ARMATURE}
    return base | kw


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (_limits(max_torque=TAU_MAX[:5]),
         r"max_torque must have one entry per joint \(6: shoulder_pan_joint, .*wrist_3_joint\), got 5"),
        (_limits(max_velocity=np.r_[VEL_MAX, 1.0]), r"max_velocity must have one entry per joint \(6: .*\), got 7"),
        (_limits(armature=[1.0, 2.0]), r"armature must have one entry per joint"),
        (_limits(max_torque=np.r_[TAU_MAX[:5], 0.0]), r"max_torque must be finite and positive .*; got wrist_3_joint = 0$"),
        (_limits(max_velocity=-VEL_MAX), r"max_velocity must be finite and positive .*shoulder_pan_joint = -2.09"),
        (_limits(armature=-ARMATURE), r"armature must be finite and non-negative"),
        (_limits(max_torque=np.r_[TAU_MAX[:5], np.nan]), r"max_torque must be finite .*wrist_3_joint = nan"),
        (_limits(max_torque="abc"), r"max_torque must be a sequence of 6 numbers"),
    ],
)
def test_robot_bad_limits(kwargs, match):
    with pytest.raises(ValueError, match=match):
        bandprec.Robot(ref_model()[0], **kwargs)


def test_robot_keeps_the_callers_model_unchanged():
    model = ref_model()[0]
    r = bandprec.Robot(model, **_limits())
    np.testing.assert_array_equal(r.armature, ARMATURE)
    assert np.all(model.armature == 0.0)


def test_robot_missing_file():
    with pytest.raises(ValueError, match="URDF file not found"):
        bandprec.Robot.from_urdf("/nonexistent/robot.urdf", **_limits())


def test_robot_not_a_urdf_file():
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "notes.urdf"
        path.write_text("this is a text file, not a robot\n")
        with pytest.raises(ValueError, match="is not a valid URDF file"):
            bandprec.Robot.from_urdf(path, **_limits())


@pytest.mark.parametrize("joint, nq, nv", [(pin.JointModelFreeFlyer, 7, 6), (pin.JointModelSpherical, 4, 3)])
def test_a_joint_of_several_coordinates_is_refused(joint, nq, nv):
    model = pin.Model()
    model.addJoint(0, joint(), pin.SE3.Identity(), "j")
    assert (model.nq, model.nv) == (nq, nv)
    with pytest.raises(ValueError, match=rf"joint 'j' is a {joint.__name__} \(nq = {nq}, nv = {nv}\)"):
        bandprec.Robot(model, max_torque=[1.0] * nv, max_velocity=[1.0] * nv)


def test_a_continuous_joint_is_an_angle():
    """(nq, nv) = (2, 1): the angle θ of (cos θ, sin θ); tests/test_continuous_joints.py checks its dynamics."""
    model = pin.Model()
    model.addJoint(0, pin.JointModelRUBZ(), pin.SE3.Identity(), "j")
    model.appendBodyToJoint(1, pin.Inertia.Random(), pin.SE3.Identity())
    robot = bandprec.Robot(model, max_torque=[1.0], max_velocity=[1.0])
    assert robot.dof == 1 and robot.model.nq == 1 and robot.continuous_joints == ("j",)
    np.testing.assert_allclose(robot.configuration(np.array([0.5])), [np.cos(0.5), np.sin(0.5)])


def test_robot_from_urdf_loads_the_ur10():
    r = bandprec.Robot.from_urdf(ur10_urdf(), **_limits())
    assert r.dof == 6 and r.model.nq == 6
    assert r.joint_names[0] == "shoulder_pan_joint"


def test_worker_errors_name_the_sample_in_the_whole_batch():
    """A sample whose matrix is singular is named by its index in the batch, in any process's share."""
    robot = bandprec.model.robots.ur10()
    q = torch.tensor([0.0, -1.2, 1.6, -1.97, -1.57, 0.0], dtype=torch.float64).expand(4, 5, 6).clone().requires_grad_()
    for workers in (0, 1):
        layer = bandprec.DynamicsLayer(robot, dt=0.008, workers=workers, trust_region=None)
        try:
            for bad in (0, 3):
                q_out, losses = layer(q, q.detach()[:, 0])
                w = torch.ones(4, dtype=torch.float64)
                w[bad] = 0.0  # no dynamics weight and no damping: H of sample `bad` is zero
                with pytest.raises(bandprec.NotPositiveDefiniteError, match=f"batch element {bad} ") as info:
                    (w * losses["torque"]).sum().backward()
                assert info.value.sample == bad
            q_out, losses = layer(q, q.detach()[:, 0])  # the layer still works afterwards
            losses["torque"].sum().backward()
            assert torch.isfinite(q.grad).all()
        finally:
            layer.close()


def test_panda_has_seven_arm_joints_and_the_manufacturers_limits():
    panda = bandprec.model.robots.panda()
    assert panda.dof == 7 and panda.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    np.testing.assert_array_equal(panda.max_torque, [87, 87, 87, 87, 12, 12, 12])
    np.testing.assert_array_equal(panda.max_velocity, [2.175] * 4 + [2.61] * 3)
    assert panda.model.existFrame("panda_hand_tcp")
    # the locked fingers' mass still counts
    full = pin.buildModelFromUrdf(str(bandprec.model.robots.panda_urdf()))
    assert pin.computeTotalMass(panda.model) == pytest.approx(pin.computeTotalMass(full), rel=1e-12)
    with pytest.raises(ValueError, match=r"cannot lock \['nope'\]: the model has no such joint; its joints are panda_joint1"):
        bandprec.Robot.from_urdf(bandprec.model.robots.panda_urdf(), max_torque=[1] * 7, max_velocity=[1] * 7,
                                 locked_joints=["nope"])
    locked = bandprec.Robot.from_urdf(
        bandprec.model.robots.panda_urdf(), max_torque=[1] * 7, max_velocity=[1] * 7,
        locked_joints={"panda_finger_joint1": 0.03, "panda_finger_joint2": 0.03},
    )
    assert locked.dof == 7

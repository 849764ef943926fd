"""The compiled task kinematics (bandprec._native.kinematics_kernels) against the torch reference path (UR10, 7-DoF Panda)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _strategies import arrays
from hypothesis import given, settings
from hypothesis import strategies as st

from bandprec._native import kernels, kinematics_kernels
from bandprec.model import robots
from bandprec.model.kinematics import Kinematics

ROBOTS = {"ur10": robots.ur10(), "panda": robots.panda()}
KINEMATICS = {name: Kinematics(robot) for name, robot in ROBOTS.items()}
FRAMES = {"ur10": ["tool0", "wrist_2_link", "shoulder_link", "base_link"], "panda": ["panda_hand", "panda_link4"]}

pytestmark = pytest.mark.skipif(not kernels.available(), reason=f"no compiled kernels: {kernels.why_unavailable()}")


def assert_close(got: torch.Tensor, want: torch.Tensor) -> None:
    """Equal to 1e-12 of the reference's scale."""
    assert got.shape == want.shape
    scale = max(1.0, float(want.detach().abs().max())) if want.numel() else 1.0
    np.testing.assert_allclose(got.detach().numpy(), want.detach().numpy(), rtol=0, atol=1e-12 * scale)


def outputs_and_grads(
    kin: Kinematics, frame: str, q: torch.Tensor, qdot: torch.Tensor, upstream: int | np.ndarray
) -> list[torch.Tensor]:
    """Placement, Jacobian, velocity and the gradients w.r.t. q and q̇ of upstream gradients on them: random
    from a seed, or given, ``[..., 18]`` (p, R, v and ω flattened in that order)."""
    q, qdot = q.clone().requires_grad_(), qdot.clone().requires_grad_()
    p, R = kin.placement(q, frame)
    v, w = kin.velocity(q, qdot, frame)
    with torch.no_grad():
        J = kin.jacobian(q, frame)
    if isinstance(upstream, int):
        gen = torch.Generator().manual_seed(upstream)
        ups = [torch.randn(x.shape, generator=gen, dtype=torch.float64) for x in (p, R, v, w)]
    else:
        parts = np.split(upstream, [3, 12, 15], axis=-1)
        ups = [torch.tensor(u.reshape(x.shape)) for u, x in zip(parts, (p, R, v, w))]
    total = sum((x * u).sum() for x, u in zip((p, R, v, w), ups))
    gq, gqdot = torch.autograd.grad(total, (q, qdot), allow_unused=True, materialize_grads=True)  # base_link: fixed
    return [p, R, J, v, w, gq, gqdot]


def backward_nodes(t: torch.Tensor) -> set[str]:
    """The names of the autograd nodes behind ``t``."""
    seen, stack = set(), [t.grad_fn]
    while stack:
        node = stack.pop()
        if node is not None and type(node).__name__ not in seen:
            seen.add(type(node).__name__)
            stack.extend(n for n, _ in node.next_functions)
    return seen


def both_paths(monkeypatch: pytest.MonkeyPatch, fn):
    """``fn()`` on the compiled path (BANDPREC_KERNELS=compiled) and on the torch path (BANDPREC_KERNELS=python)."""
    monkeypatch.setenv("BANDPREC_KERNELS", "compiled")
    compiled = fn()
    monkeypatch.setenv("BANDPREC_KERNELS", "python")
    reference = fn()
    monkeypatch.delenv("BANDPREC_KERNELS")
    return compiled, reference


def test_the_compiled_path_is_taken_by_default():
    for name, kin in KINEMATICS.items():
        q = torch.zeros(3, kin.dof, dtype=torch.float64, requires_grad=True)
        assert kin._compiled(q) is not None, name
        p, R = kin.placement(q, FRAMES[name][0])
        assert "_PlacementBackward" in backward_nodes(p)
        v, _ = kin.velocity(q, q.detach(), FRAMES[name][0])
        assert "_VelocityBackward" in backward_nodes(v)


@st.composite
def states(draw, dof: int):
    """(q, q̇) [*shape, D] in ±3 times a scale of 0.1, 1 or 3, and upstream gradients [*shape, 18] in ±3, for a
    batch shape of one or two dimensions of 1..5 (one array drawn)."""
    shape = draw(st.lists(st.integers(1, 5), min_size=1, max_size=2))
    scale = draw(st.sampled_from([0.1, 1.0, 3.0]))
    raw = draw(arrays((*shape, 2 * dof + 18)))
    return torch.tensor(scale * raw[..., :dof]), torch.tensor(scale * raw[..., dof : 2 * dof]), raw[..., 2 * dof :]


@pytest.mark.parametrize("name", sorted(ROBOTS))
@settings(max_examples=20, deadline=None)
@given(data=st.data(), frame=st.integers(0, 3), threads=st.integers(1, 3))
def test_compiled_matches_torch(name, data, frame, threads):
    kin = Kinematics(ROBOTS[name], threads=threads)
    frame_name = FRAMES[name][frame % len(FRAMES[name])]
    q, qdot, upstream = data.draw(states(kin.dof))
    with pytest.MonkeyPatch.context() as mp:
        compiled, reference = both_paths(mp, lambda: outputs_and_grads(kin, frame_name, q, qdot, upstream))
    for got, want in zip(compiled, reference):
        assert_close(got, want)


def test_many_states_on_threads_match_one_thread():
    """A batch large enough to be split (more than MIN_SHARE states a thread) gives the one-thread numbers."""
    gen = torch.Generator().manual_seed(1)
    q = torch.randn(16, 30, 6, generator=gen, dtype=torch.float64)
    one, three = Kinematics(ROBOTS["ur10"], threads=1), Kinematics(ROBOTS["ur10"], threads=3)
    assert kinematics_kernels.thread_count(3, q[..., 0].numel()) == 3
    for a, b in zip(outputs_and_grads(one, "tool0", q, q.flip(0), 2), outputs_and_grads(three, "tool0", q, q.flip(0), 2)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_gradcheck_of_the_compiled_functions(name):
    kin, frame = KINEMATICS[name], FRAMES[name][0]
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(3, kin.dof, generator=gen, dtype=torch.float64, requires_grad=True)
    qdot = torch.randn(3, kin.dof, generator=gen, dtype=torch.float64, requires_grad=True)
    assert kin._compiled(q) is not None
    assert torch.autograd.gradcheck(lambda x: kin.placement(x, frame), (q,))
    assert torch.autograd.gradcheck(lambda x, y: kin.velocity(x, y, frame), (q, qdot))
    assert torch.autograd.gradcheck(lambda y: kin.velocity(q.detach(), y, frame), (qdot,))  # q̇ alone


def test_jacobian_with_a_gradient_takes_the_torch_path():
    """The compiled Jacobian has no backward: with a gradient required, jacobian() is the torch path's."""
    kin = KINEMATICS["ur10"]
    q = torch.randn(2, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(3), requires_grad=True)
    J = kin.jacobian(q, "tool0")
    assert J.grad_fn is not None and "_PlacementBackward" not in backward_nodes(J)
    assert torch.autograd.gradcheck(lambda x: kin.jacobian(x, "tool0"), (q,))
    with torch.no_grad():
        assert_close(kin.jacobian(q, "tool0"), J)


def test_broadcast_shapes_and_their_gradients(monkeypatch):
    kin = KINEMATICS["panda"]
    gen = torch.Generator().manual_seed(4)
    q = torch.randn(2, 1, 3, kin.dof, generator=gen, dtype=torch.float64)
    qdot = torch.randn(4, 1, kin.dof, generator=gen, dtype=torch.float64)

    def run():
        x, y = q.clone().requires_grad_(), qdot.clone().requires_grad_()
        v, w = kin.velocity(x, y, "panda_hand")
        p, R = kin.placement(x, "panda_hand")
        assert v.shape == w.shape == (2, 4, 3, 3) and p.shape == (2, 1, 3, 3) and R.shape == (2, 1, 3, 3, 3)
        gx, gy = torch.autograd.grad(v.sum() + w.square().sum() + p.sum() + R[..., 2].sum(), (x, y))
        assert gx.shape == q.shape and gy.shape == qdot.shape
        return [v, w, p, R, gx, gy]

    for got, want in zip(*both_paths(monkeypatch, run)):
        assert_close(got, want)
    p, R = kin.placement(q[0, 0, 0], "panda_hand")  # a single configuration [D]
    assert p.shape == (3,) and R.shape == (3, 3)


def test_double_backward_raises_a_clear_error():
    kin = KINEMATICS["ur10"]
    q = torch.randn(2, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(5), requires_grad=True)
    (g,) = torch.autograd.grad(kin.placement(q, "tool0")[0].square().sum(), q, create_graph=True)
    with pytest.raises(RuntimeError, match="differentiate twice"):
        g.sum().backward()


def test_other_dtypes_and_the_python_mode_take_the_torch_path(monkeypatch):
    q64 = torch.randn(2, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    single = Kinematics(ROBOTS["ur10"], dtype=torch.float32)
    assert single._compiled(q64.float()) is None
    p32, _ = single.placement(q64, "tool0")
    assert p32.dtype == torch.float32
    np.testing.assert_allclose(p32.numpy(), KINEMATICS["ur10"].position(q64, "tool0").numpy(), atol=1e-5)
    monkeypatch.setenv("BANDPREC_KERNELS", "python")
    assert KINEMATICS["ur10"]._compiled(q64) is None
    p, _ = KINEMATICS["ur10"].placement(q64.clone().requires_grad_(), "tool0")
    assert p.grad_fn is not None and "_PlacementBackward" not in backward_nodes(p)


def test_without_the_extension(monkeypatch):
    """A missing extension falls back to the torch path silently, unless BANDPREC_KERNELS=compiled."""
    monkeypatch.setattr(kernels, "_kernels", None)
    monkeypatch.setattr(kernels, "_IMPORT_ERROR", "bandprec._native._kernels could not be imported (No module named x)")
    kin = Kinematics(ROBOTS["ur10"])
    q = torch.randn(2, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    assert_close(kin.position(q, "tool0"), KINEMATICS["ur10"].position(q, "tool0"))
    assert kin._compiled(q) is None
    monkeypatch.setenv("BANDPREC_KERNELS", "compiled")
    with pytest.raises(kernels.KernelError, match="BANDPREC_KERNELS=compiled, but bandprec._native._kernels could not be"):
        kin.position(q, "tool0")


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        Kinematics(ROBOTS["ur10"], threads=0)
    kin = KINEMATICS["ur10"]
    k = kin._compiled(torch.zeros(1, 6, dtype=torch.float64))
    q = np.zeros((2, 6))
    with pytest.raises(ValueError, match=r"q must have shape \[N, 6\]"):
        k.placement(np.zeros((2, 5)), [0], np.empty((2, 1, 3)), np.empty((2, 1, 3, 3)), None, 1)
    with pytest.raises(ValueError, match=r"R must have shape \[2, 2, 3, 3\]"):
        k.placement(q, [0, 1], np.empty((2, 2, 3)), np.empty((2, 1, 3, 3)), None, 1)
    with pytest.raises(ValueError, match="jacobian must be a writeable C-contiguous float64 array"):
        k.placement(q, [0], np.empty((2, 1, 3)), np.empty((2, 1, 3, 3)), np.empty((2, 1, 6, 6), dtype=np.float32), 1)
    with pytest.raises(ValueError, match="frame index 999 is out of range"):
        k.placement(q, [0, 999], np.empty((2, 2, 3)), np.empty((2, 2, 3, 3)), None, 1)
    with pytest.raises(ValueError, match="frame index 999 is out of range"):
        k.velocity(q, q, 999, np.empty((2, 6)), None, None, 1)
    with pytest.raises(ValueError, match=r"qdot must have shape \[2, 6\]"):
        k.velocity(q, np.zeros((3, 6)), 0, np.empty((2, 6)), None, None, 1)
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        k.velocity(q, q, 0, np.empty((2, 6)), None, None, 0)


@pytest.mark.parametrize("name", sorted(ROBOTS))
@settings(max_examples=15, deadline=None)
@given(n=st.integers(1, 4), data=st.data())
def test_several_frames_at_once(name, n, data):
    """``placements`` of several frames equals their ``placement`` one by one, with gradients, on both paths."""
    kin = KINEMATICS[name]
    frames = list(dict.fromkeys(FRAMES[name] + [kin.frame_names[1], kin.frame_names[-1]]))
    f = len(frames)
    raw = data.draw(arrays((n, 3, kin.dof + 12 * f)))  # q in ±2, then the upstream gradients of p and R in ±3
    q0 = raw[..., : kin.dof] * (2.0 / 3.0)
    upstream_p = raw[..., kin.dof : kin.dof + 3 * f].reshape(n, 3, f, 3)
    upstream_r = raw[..., kin.dof + 3 * f :].reshape(n, 3, f, 3, 3)
    out = {}
    for path in ("compiled", "python"):
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("BANDPREC_KERNELS", path)
            q = torch.tensor(q0, requires_grad=True)
            p, R = kin.placements(q, frames)
            one = [kin.placement(q, f) for f in frames]
            assert_close(p, torch.stack([x[0] for x in one], -2))
            assert_close(R, torch.stack([x[1] for x in one], -3))
            loss = (p * torch.tensor(upstream_p)).sum() + (R * torch.tensor(upstream_r)).sum()
            (grad,) = torch.autograd.grad(loss, q)
            out[path] = (p.detach(), R.detach(), grad)
    for got, want in zip(out["compiled"], out["python"]):
        assert_close(got, want)

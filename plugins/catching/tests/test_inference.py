"""The planner's NumPy forward (bandprec_catching.plan.inference) against the torch model, and Catcher.plan against refine()."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from bandprec_catching import Catching, sample_throws
from bandprec_catching.plan.inference import FrozenModel
from bandprec_catching.plan.planner import Catcher
from bandprec_catching.plan.refinement import refine
from hypothesis import given, settings
from hypothesis import strategies as st

SHIPPED = Catcher.load()
TASK = Catching()


def random_model(seed: int, fixed_catch_time: bool = False) -> torch.nn.Module:
    torch.manual_seed(seed)
    model = Catching(fixed_catch_time=fixed_catch_time).build_model() if fixed_catch_time else TASK.build_model()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))  # the last layer starts at zero: give every weight a value
    return model.eval()


def close(got: np.ndarray, want: np.ndarray, rel: float = 1e-12) -> None:
    scale = max(1.0, float(np.nanmax(np.abs(want)))) if np.size(want) else 1.0
    np.testing.assert_allclose(got, want, rtol=0, atol=rel * scale)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 6), margin=st.sampled_from([0.0, 0.5]),
       which=st.sampled_from(["shipped", "random", "fixed catch time"]))
def test_numpy_forward_matches_the_torch_model(seed, n, margin, which):
    model = {"shipped": lambda: SHIPPED.model, "random": lambda: random_model(seed),
             "fixed catch time": lambda: random_model(seed, fixed_catch_time=True)}[which]()
    throws = sample_throws(n, torch.Generator().manual_seed(seed), margin=margin)
    frozen = FrozenModel.of(model)
    with torch.no_grad():
        want = model.timing(throws)
        traj = model(throws, timing=want)
    got = frozen.timing(throws.numpy())
    assert set(got) == set(want)
    for key in want:
        if key == "ok":
            np.testing.assert_array_equal(got[key], want[key].numpy())
        else:
            close(got[key], want[key].numpy())
    close(frozen.trajectory(got), traj.q.numpy())


def test_a_changed_model_is_snapshotted_again():
    model = random_model(1)
    first = FrozenModel.of(model)
    assert FrozenModel.of(model) is first  # unchanged: the same snapshot
    with torch.no_grad():
        model.trajectory.l6.bias.add_(0.01)  # in place, as an optimizer step
    second = FrozenModel.of(model)
    assert second is not first
    throws = sample_throws(2, torch.Generator().manual_seed(0)).numpy()
    timing = second.timing(throws)
    with torch.no_grad():
        close(second.trajectory(timing), model(torch.from_numpy(throws)).q.numpy())
    model.load_state_dict(random_model(2).state_dict())  # new weights copied in: new versions
    third = FrozenModel.of(model)
    assert third is not second
    model.trajectory.l1.weight = torch.nn.Parameter(torch.zeros_like(model.trajectory.l1.weight))  # replaced
    fourth = FrozenModel.of(model)
    assert fourth is not third
    model.trajectory.l6 = torch.nn.Linear(150, model.trajectory.l6.out_features, dtype=torch.float64)  # a new submodule
    fifth = FrozenModel.of(model)
    assert fifth is not fourth
    close(fifth.trajectory(fifth.timing(throws)), model(torch.from_numpy(throws)).q.detach().numpy())
    model.trajectory.act.negative_slope = 0.2  # a setting
    assert FrozenModel.of(model) is not fifth
    model.fixed_catch_time = True
    sixth = FrozenModel.of(model)
    assert sixth.fixed_catch_time
    with torch.no_grad():
        model.q0.data.add_(0.1)  # through .data: no version counter sees it
    assert FrozenModel.of(model) is sixth
    FrozenModel.forget(model)
    close(FrozenModel.of(model).q0, model.q0.detach().numpy())


@pytest.mark.parametrize("method", ["kinematic", "none"])
def test_plan_matches_refine(method):
    """Catcher.plan's NumPy path gives refine()'s plans (the torch path) to rounding, the refinement's verdicts equal."""
    throws = sample_throws(40, torch.Generator().manual_seed(7), margin=0.2)
    plan = SHIPPED.plan(throws[:, :3].numpy(), throws[:, 3:].numpy(), refine=method != "none")
    assert plan.served.all()
    traj = refine(SHIPPED.task.geometry, SHIPPED.model, throws, method)
    close(plan.q, traj.q.numpy(), 1e-10)
    close(plan.t_catch, traj.extras["t_catch"].numpy())
    close(plan.catch_error, traj.extras["catch_error"].numpy(), 1e-8)
    if method == "kinematic":
        np.testing.assert_array_equal(plan.refined, traj.extras["refined"].numpy())


def test_another_model_class_plans_in_torch(monkeypatch):
    """A model that is not exactly a CatchingModel (a subclass may change its forward) is planned in torch."""
    class Tweaked(type(SHIPPED.model)):
        pass

    model = SHIPPED.task.build_model()
    model.load_state_dict(SHIPPED.model.state_dict())
    model.__class__ = Tweaked
    catcher = Catcher(SHIPPED.task, model)
    monkeypatch.setattr(FrozenModel, "of", lambda m: pytest.fail("the NumPy path was taken for a subclass"))
    throws = sample_throws(5, torch.Generator().manual_seed(3))
    plan = catcher.plan(throws[:, :3].numpy(), throws[:, 3:].numpy())
    monkeypatch.undo()
    close(plan.q, SHIPPED.plan(throws[:, :3].numpy(), throws[:, 3:].numpy()).q, 1e-10)

"""Regression tests of the fault probe (issue 15): items 3, 7 and 9, and the minor ones of the catching plugin."""

from __future__ import annotations

import os
import re
from pathlib import Path

import bandprec_catching
import numpy as np
import pytest
import torch
from bandprec_catching import sample_throws
from bandprec_catching.evaluation import catch_error
from bandprec_catching.plan.planner import CATCH_TOLERANCE, SHIPPED_MODEL, Catcher, export
from bandprec_catching.plan.refinement import METHODS

from bandprec.cli import main
from bandprec.errors import CheckpointError

#: A throw within the networks' 4σ range whose catch point the arm cannot reach (issue 15, item 3).
UNREACHABLE = ([4.7, 0.8, -0.905], [-3.2, 0.0, 5.81])
#: Finite throws whose arithmetic overflows (item 7), each with a sane velocity or an absurd one.
ABSURD = [([1e307, 0.0, 0.0], [0.0, 0.0, 0.0]), ([0.0, 0.0, 1e307], [0.0, 0.0, 1e307]),
          ([1.7e308, -1.7e308, 1.7e308], [-1.7e308, 1e308, 1.7e308])]


@pytest.fixture(scope="module")
def shipped() -> Catcher:
    return Catcher.load()


def _args(p0: list[float], v0: list[float]) -> list[str]:
    return ["catch", "--position", *map(str, p0), "--velocity", *map(str, v0)]


# -- item 3: ok means "expected to catch" -------------------------------------------------


def test_a_throw_the_arm_cannot_reach_is_not_ok(shipped):
    throws = sample_throws(4, torch.Generator().manual_seed(3)).numpy()
    p0, v0 = np.vstack([throws[:, :3], [UNREACHABLE[0]]]), np.vstack([throws[:, 3:], [UNREACHABLE[1]]])
    plan = shipped.plan(p0, v0)
    assert plan.served.all()  # all within the training distribution's 4σ: the old ok was true for all five
    assert plan.ok.tolist() == [True] * 4 + [False] and plan.refined.tolist() == [True] * 4 + [False]
    assert plan.catch_error[:4].max() < 1e-6 and plan.catch_error[4] > 0.1
    assert plan.reason[:4].tolist() == [""] * 4
    assert re.fullmatch(r"the bat–ball distance at the catch is \d+\.\d mm, more than the tolerance of 20 mm; "
                        r"our refinement did not converge .*", plan.reason[4])
    assert plan.t_catch[4] > 0.5 and not np.allclose(plan.q[4], plan.q_start)  # the plan is kept, to look at


def test_ok_is_the_tolerance_on_the_plans_own_distance(shipped):
    grid = shipped.task.test_inputs()[::40].numpy()  # 100 states of the test grid
    p0, v0 = np.vstack([grid[:, :3], [UNREACHABLE[0]]]), np.vstack([grid[:, 3:], [UNREACHABLE[1]]])
    for method in METHODS:
        plan = shipped.plan(p0, v0, refine=method)
        error = catch_error(shipped.task.geometry, plan.trajectory()).numpy()
        np.testing.assert_allclose(plan.catch_error, error, rtol=0, atol=1e-9)  # the refined plan's, where refined
        np.testing.assert_array_equal(plan.ok, plan.served & (error <= CATCH_TOLERANCE))
        assert not plan.ok[-1] and all(("mm, more than" in r) == (not ok) for r, ok in zip(plan.reason, plan.ok))
    assert not shipped.plan(p0, v0, refine=False).ok.all()  # the network's own plans miss by up to ~85 mm on the grid
    assert shipped.plan(p0, v0, refine=False, tolerance=1.0).ok.all()
    with pytest.raises(ValueError, match="tolerance"):
        shipped.plan(p0, v0, tolerance=-1.0)


def test_catch_exits_3_for_a_plan_that_is_not_ok_and_still_prints_it(capsys):
    assert main(_args(*UNREACHABLE)) == 3
    out = capsys.readouterr().out.strip().splitlines()
    distance = re.search(r"bat–ball distance at the catch: (\d+\.\d) mm", "\n".join(out))
    assert distance and float(distance.group(1)) > 100 and out[0].startswith("catch at t = ")
    assert out[-1].startswith("this plan is not expected to catch: the bat–ball distance at the catch is ")
    assert main([*_args(*UNREACHABLE), "--tolerance", "1000"]) == 0


def test_a_plan_that_is_not_ok_is_still_simulated(shipped):
    pytest.importorskip("mujoco")
    from bandprec_catching.physics.simulation import MISSED, simulate

    result = simulate(shipped.plan(np.array([UNREACHABLE[0]]), np.array([UNREACHABLE[1]])))
    assert result.verdict.tolist() == [MISSED] and result.served == 1  # the physics agrees with ok = false


# -- item 7: absurd inputs -------------------------------------------------------------------


def test_absurd_finite_throws_are_not_served_and_non_finite_ones_refused(shipped):
    good = sample_throws(1, torch.Generator().manual_seed(0)).numpy()
    p0 = np.array([good[0, :3]] + [p for p, _ in ABSURD])
    v0 = np.array([good[0, 3:]] + [v for _, v in ABSURD])
    for method in METHODS:
        plan = shipped.plan(p0, v0, refine=method)
        assert plan.ok.tolist() == [True, False, False, False] and plan.served.tolist() == [True, False, False, False]
        assert all(plan.reason[1:]) and not plan.reason[0]
        for array in (plan.q, plan.t_catch, plan.p_catch, plan.v_catch):
            assert np.isfinite(array).all()
        np.testing.assert_array_equal(plan.q[1:], np.broadcast_to(plan.q_start, plan.q[1:].shape))
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match=r"must be finite; throw\(s\) \[1\]"):
            shipped.plan(p0[:2], np.array([v0[0], [0.0, bad, 0.0]]))


def test_catch_reports_an_absurd_throw_in_one_line(capsys):
    assert main(_args([1e307, 0.0, 0.0], [0.0, 0.0, 0.0])) == 1
    assert capsys.readouterr().out.startswith("this throw cannot be served: far outside the training distribution")
    assert main(_args([0.0, 0.0, 1e307], [0.0, 0.0, 1e307])) == 1
    assert "overflow" in capsys.readouterr().out
    assert main(_args([0.0, 0.0, 0.0], [0.0, float("nan"), 0.0])) == 2
    assert "must be finite" in capsys.readouterr().err


# -- item 9: model files are checked before anything large is built ------------------------


def _model_file(tmp_path, name: str, **fields: object) -> str:
    data = torch.load(Path(bandprec_catching.__file__).parent / SHIPPED_MODEL, map_location="cpu", weights_only=True)
    data.update(fields)
    path = tmp_path / name
    torch.save(data, path)
    return str(path)


def test_model_file_options_are_bounded_before_the_model_is_built(tmp_path, monkeypatch):
    from bandprec_catching.task import Catching

    def no_model(self):
        raise AssertionError("the model was built from options that were not checked")

    monkeypatch.setattr(Catching, "build_model", no_model)
    path = _model_file(tmp_path, "huge.pt", task_options={"knots": 10**5})  # 10**6 would take 7.2 GB
    with pytest.raises(CheckpointError, match=r"huge.pt holds invalid task options: task Catching: knots must be an "
                       r"integer in \[1, 2000\], got 100000"):
        Catcher.load(path)
    path = _model_file(tmp_path, "typed.pt", task_options={"knots": "225", "scene": {"r_ball": "big"}})
    with pytest.raises(CheckpointError) as info:
        Catcher.load(path)
    assert "knots must be an integer" in str(info.value) and "scene.r_ball must be a number > 0" in str(info.value)


def test_weights_that_do_not_fit_the_options_are_named_in_full(tmp_path, capsys):
    path = _model_file(tmp_path, "short.pt", task_options={"knots": 10})  # weights of 225 knots
    with pytest.raises(CheckpointError) as info:
        Catcher.load(path)
    first = str(info.value).splitlines()[0]
    assert "trajectory.l6.weight (1350, 150) (expected (60, 150))" in first
    assert "trajectory.l6.bias (1350,) (expected (60,))" in first
    state = dict(torch.load(path, weights_only=True)["model"])
    del state["catch_time.net.0.weight"]
    state["extra.weight"] = torch.zeros(2)
    path = _model_file(tmp_path, "edited.pt", model=state)
    with pytest.raises(CheckpointError, match=r"missing catch_time.net.0.weight; unexpected extra.weight$"):
        Catcher.load(path)
    assert main([*_args(*UNREACHABLE), "--model", path]) == 2
    assert "missing catch_time.net.0.weight; unexpected extra.weight" in capsys.readouterr().err


# -- minor: a model of another task, output paths -------------------------------------------


@pytest.fixture(scope="module")
def reaching_run(tmp_path_factory):
    pytest.importorskip("bandprec_reaching")
    from bandprec.training import train as tr

    run = tmp_path_factory.mktemp("reaching") / "run"
    config = tr.resolve_config({"task": "reaching", "steps": 1, "workers": 0, "task_options": {"knots": 4, "hidden": 4}})
    tr.train(config, run, progress=False)
    return run


def test_a_model_of_another_task_is_refused_by_name(reaching_run, tmp_path, capsys):
    with pytest.raises(CheckpointError, match=r"is a run of task 'reaching', not a catching model"):
        Catcher.load(reaching_run)
    assert main([*_args(*UNREACHABLE), "--model", str(reaching_run)]) == 2
    err = capsys.readouterr().err
    assert "task 'reaching', not a catching model" in err and "mat1" not in err
    with pytest.raises(CheckpointError, match="task 'reaching'"):
        export(reaching_run, tmp_path / "reaching.pt")
    with pytest.raises(CheckpointError, match=r"is a model of task 'reaching', not a catching model"):
        Catcher.load(_model_file(tmp_path, "foreign.pt", task="reaching"))


@pytest.fixture
def no_planning(monkeypatch):
    def refuse(*args: object, **kwargs: object):
        raise AssertionError("the model was loaded before the output path was checked")

    monkeypatch.setattr(Catcher, "load", refuse)


def test_output_paths_are_checked_before_planning(tmp_path, no_planning, capsys):
    afile = tmp_path / "a.txt"
    afile.write_text("")
    cases = [
        ([*_args(*UNREACHABLE), "--plot", str(afile)], "is not a directory"),
        ([*_args(*UNREACHABLE), "--plot", str(afile / "pictures")], "is not a directory"),
        (["simulate", "--throws", "2", "--json", str(tmp_path)], "is a directory, not a file"),
        (["simulate", "--throws", "2", "--json", str(tmp_path / "missing" / "s.json")], "there is no directory"),
    ]
    if os.geteuid() != 0:  # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        cases += [([*_args(*UNREACHABLE), "--plot", str(locked / "pictures")], "is not writable"),
                  (["simulate", "--json", str(locked / "s.json")], "is not writable")]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("bandprec: error: ") and message in err and len(err.splitlines()) == 1, err


def test_a_catch_before_the_first_knot_is_not_claimed_refined():
    """The ramp cannot move q(t) for t < Δt (its other end is the fixed start): the solve's residual
    would not be the plan's error there, so such a catch is left unrefined and its error is the plan's."""
    from bandprec_catching.plan.refinement import kinematic_correction
    from bandprec_catching.task import Catching

    task = Catching(knots=10)
    with torch.no_grad():
        traj = task.build_model()(sample_throws(2, torch.Generator().manual_seed(1)))
    traj.extras["t_catch"] = torch.tensor([0.004, 0.04], dtype=torch.float64)  # before knot 1; at knot 5
    fixed = kinematic_correction(task.geometry, traj)
    assert fixed.extras["refined"].tolist() == [False, True]
    error = catch_error(task.geometry, fixed)
    torch.testing.assert_close(fixed.extras["catch_error"], error, rtol=0, atol=1e-12)
    assert error[1] < 1e-6 < error[0]

"""The plugin contract: three required methods and the constructor's robot; every other member has a default.

The worked example of docs/plugins.md, ``examples/minimal_plugin``, is installed as a real plugin (a
distribution with an entry point, into a temporary folder) and listed, trained and evaluated by the command (its
main(), in one fresh process that sees the installed plugin).
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch

import bandprec
from bandprec.model import robots

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "minimal_plugin"


def _example_module():
    """The example's module, loaded from its file (not put on sys.path: no other test sees it as a plugin)."""
    spec = importlib.util.spec_from_file_location("bandprec_minimal", EXAMPLE / "src" / "bandprec_minimal" / "__init__.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_example = _example_module()
HOME, Minimal = _example.HOME, _example.Minimal


def test_the_contract_requires_three_methods():
    assert bandprec.Task.__abstractmethods__ == {"sample", "build_model", "loss_terms"}


def test_a_task_without_a_robot_says_how_to_give_one():
    class NoRobot(Minimal):
        def __init__(self, **options):
            bandprec.Task.__init__(self, **options)

    with pytest.raises(TypeError, match=r"task NoRobot has no robot: pass it to Task.__init__"):
        _ = NoRobot().robot


def test_robot_and_dt_are_positional_so_options_may_use_their_names():
    class Named(Minimal):
        default_options = {**Minimal.default_options, "robot": "ur10", "dt": 0.01}

    task = Named(robot="ur10", dt=0.02)
    assert task.options["robot"] == "ur10" and task.options["dt"] == 0.02
    assert task.dt == 0.008 and task.robot.name == robots.ur10().name
    with pytest.raises(ValueError, match="dt must be a positive number of seconds"):
        bandprec.Task.__init__(task, robots.ur10(), -1.0)
    with pytest.raises(TypeError, match="robot must be a bandprec.Robot"):
        bandprec.Task.__init__(task, "ur10")


def test_the_defaults_schedule_test_set_and_evaluation():
    task = Minimal(knots=10)
    weights = task.schedule().weights(0)
    assert weights == {**bandprec.tasks.PAPER_DYNAMICS_WEIGHTS, "position": 1e3}
    inputs = task.test_inputs()
    assert inputs.shape == (task.test_size, 3)
    torch.testing.assert_close(inputs, task.test_inputs(), rtol=0, atol=0)  # the same fixed set every time
    model = task.build_model()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.05, generator=torch.Generator().manual_seed(1))
    metrics = task.evaluate(model, inputs[:5])
    # the reference: Pinocchio's own forward kinematics and RNEA, knot by knot
    robot = task.robot
    data = robot.model.createData()
    with torch.no_grad():
        q = model(inputs[:5]).q.numpy()
    distances, torque, velocity = [], np.zeros(5), np.zeros(5)
    for b in range(5):
        pin.framesForwardKinematics(robot.model, data, q[b, -1])
        distances.append(np.sum((data.oMf[robot.model.getFrameId("tool0")].translation - inputs[b].numpy()) ** 2))
        knots = np.concatenate([[HOME.numpy()] * 2, q[b], q[b, -1:]])  # q_-1 = q_0, q_{T+1} = q_T
        for t in range(1, len(knots) - 1):
            v = (knots[t + 1] - knots[t]) / 0.008
            a = (knots[t + 1] + knots[t - 1] - 2 * knots[t]) / 0.008**2
            tau = pin.rnea(robot.model, data, knots[t], v, a)
            torque[b] = max(torque[b], float(np.max(np.abs(tau) / robot.max_torque)))
            velocity[b] = max(velocity[b], float(np.max(np.abs(v) / robot.max_velocity)))
    assert metrics["position_mean"] == pytest.approx(np.mean(distances), rel=1e-12)
    assert metrics["max_torque_ratio"] == pytest.approx(torque.max(), rel=1e-9)
    assert metrics["max_velocity_ratio"] == pytest.approx(velocity.max(), rel=1e-12)
    assert metrics["torque_limit_exceeded"] == int((torque > 1).sum())
    assert metrics["velocity_limit_exceeded"] == int((velocity > 1).sum())
    assert metrics["test_inputs"] == 5


def test_the_example_installs_as_a_plugin_trains_and_evaluates(tmp_path):
    target, source = tmp_path / "site", tmp_path / "minimal_plugin"
    shutil.copytree(EXAMPLE, source)  # a copy: the build leaves its egg-info beside the sources, not in the repository
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
         "--target", str(target), str(source)],
        check=True, timeout=300, capture_output=True,
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(target), os.environ.get("PYTHONPATH", "")])}

    run = tmp_path / "run"
    tasks, _, report = _commands(env, ["tasks"], ["train", "minimal", "--steps", "3", "--out", str(run), "--quiet"],
                                 ["eval", str(run)])
    assert "minimal" in tasks
    log = (run / "log.csv").read_text().splitlines()
    assert log[0].startswith("step,") and len(log) == 4
    assert "position_mean" in report and "max_velocity_ratio" in report


_COMMANDS = """
import contextlib, io, json, sys
from bandprec.cli import main
results = []
for args in json.loads(sys.argv[1]):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(args)
    results.append((code, out.getvalue()))
print(json.dumps(results))
"""


def _commands(env: dict[str, str], *commands: list[str]) -> list[str]:
    """``bandprec ARGS`` for each of ``commands``, one after the other, by the command's main() in one fresh process
    that sees the installed plugin (one start of torch, not one each): the output of each; each must exit 0."""
    out = subprocess.run([sys.executable, "-c", _COMMANDS, json.dumps(commands)], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    results = json.loads(out.stdout.splitlines()[-1])
    assert [code for code, _ in results] == [0] * len(commands), (results, out.stderr)
    return [text for _, text in results]

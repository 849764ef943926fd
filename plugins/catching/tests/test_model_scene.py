"""A model file carries its scene (issue 27, item 3, and the low item on ``catch --model RUN/checkpoint.pt``).

A run's ``model.pt`` and ``checkpoint.pt``, and what :meth:`Catcher.save` and :func:`export` write, hold the task
options the model was trained with; ``Catcher.load``, ``bandprec catch --model`` and ``bandprec simulate MODEL`` plan
for that scene (here the base at (0.5, 0) and a 60 mm ball), not the default one. A file of an older version without
options loads for the default scene with a warning that says so; the shipped model loads without one.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import bandprec_catching
import pytest
import torch
from bandprec_catching import sample_throws
from bandprec_catching.plan.planner import SHIPPED_MODEL, Catcher, export
from bandprec_catching.scene import SceneConfig

from bandprec.cli import main
from bandprec.errors import CheckpointError
from bandprec.training import train as tr
from bandprec.training.rundir import load_checkpoint

SCENE = {"base_position": [0.5, 0.0, -0.03], "r_ball": 0.06}
EXPECTED = SceneConfig(base_position=(0.5, 0.0, -0.03), r_ball=0.06)
THROW = (["1.0", "0.3", "-0.4"], ["0.0", "0.0", "4.0"])


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A one-step catching run for another scene: config.json, checkpoint.pt and model.pt."""
    path = tmp_path_factory.mktemp("scene") / "run"
    options = {"knots": 8, "test_grid": [1, 1, 1, 1, 1, 1], "scene": SCENE}
    tr.train(tr.resolve_config({"task": "catching", "steps": 1, "workers": 0, "task_options": options}), path,
             progress=False)
    return path


def _without_options(source: Path, target: Path, *keys: str) -> Path:
    """``source`` as an older version wrote it: without ``keys`` (and without a checksum)."""
    data = load_checkpoint(source)
    for key in keys:
        data.pop(key, None)
    torch.save(data, target)
    return target


@pytest.mark.parametrize("name", ["model.pt", "checkpoint.pt"])
def test_a_runs_model_file_plans_for_the_scene_it_was_trained_for(run, name):
    data = load_checkpoint(run / name)
    assert data["task_options"]["scene"] == SCENE
    catcher = Catcher.load(run / name)
    assert catcher.task.scene == EXPECTED and catcher.task.knots == 8
    throws = sample_throws(2, torch.Generator().manual_seed(1)).numpy()
    plan = catcher.plan(throws[:, :3], throws[:, 3:])
    assert plan.scene == EXPECTED
    directory = Catcher.load(run)  # the run directory's config.json says the same
    for key, value in directory.model.state_dict().items():
        torch.testing.assert_close(catcher.model.state_dict()[key], value, rtol=0, atol=0)


def test_saved_and_exported_files_carry_the_scene(run, tmp_path):
    catcher = Catcher.load(run)
    catcher.save(tmp_path / "saved.pt")
    export(run, tmp_path / "exported.pt")
    for path in (tmp_path / "saved.pt", tmp_path / "exported.pt"):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            again = Catcher.load(path)
        assert again.task.scene == EXPECTED and again.task.options == catcher.task.options


SHIPPED = Path(bandprec_catching.__file__).parent / SHIPPED_MODEL


def test_a_file_without_options_loads_for_the_default_scene_with_a_warning(tmp_path):
    old = _without_options(SHIPPED, tmp_path / "old.pt", "task_options")  # weights of the default 225 knots
    with pytest.warns(UserWarning, match=r"old.pt holds no task options .* planned for the default catching scene "
                      r"\(the UR10's base at \(0.2, 0.3, -0.03\) m, a 40 mm ball"):
        catcher = Catcher.load(old)
    assert catcher.task.scene == SceneConfig()


def test_an_old_checkpoint_without_a_task_name_loads_with_a_warning(tmp_path):
    """An older checkpoint's ``task`` is its schedule's state, {'blend': 0.0}: no task name to refuse it by."""
    data = load_checkpoint(SHIPPED)
    del data["task_options"]
    data["task"] = {"blend": 0.0}
    torch.save(data, tmp_path / "old-checkpoint.pt")
    with pytest.warns(UserWarning, match="old-checkpoint.pt holds no task options"):
        assert Catcher.load(tmp_path / "old-checkpoint.pt").task.scene == SceneConfig()


def test_the_shipped_model_loads_without_a_warning():
    options = load_checkpoint(SHIPPED)["task_options"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        catcher = Catcher.load()
    assert catcher.task.scene == SceneConfig(**{k: tuple(v) if isinstance(v, list) else v
                                               for k, v in options.get("scene", {}).items()})


def test_catch_with_a_runs_checkpoint_names_its_task(run, tmp_path, capsys):
    code = main(["catch", "--position", *THROW[0], "--velocity", *THROW[1], "--model", str(run / "checkpoint.pt")])
    captured = capsys.readouterr()
    assert code in (0, 1, 3), captured.err  # planned (a one-step model may well miss), not refused
    assert captured.err == "" and captured.out
    data = load_checkpoint(run / "checkpoint.pt")
    data["task_name"] = "reaching"
    torch.save(data, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match=r"foreign.pt is a model of task 'reaching', not a catching model"):
        Catcher.load(tmp_path / "foreign.pt")
    code = main(["catch", "--position", *THROW[0], "--velocity", *THROW[1], "--model", str(tmp_path / "foreign.pt")])
    assert code == 2 and "task 'reaching', not a catching model" in capsys.readouterr().err


def test_simulate_plans_for_the_models_scene(run, monkeypatch, capsys):
    import bandprec_catching.physics.envelope as envelope

    seen = []

    class Stop(Exception):
        pass

    def record(plan, cells, **kwargs):
        seen.append((plan.scene, [c.scene(plan.scene) for c in cells]))
        raise Stop

    monkeypatch.setattr(envelope, "simulate_envelope", record)
    for flag, value in (("--restitution", "0.3"), ("--ball-radius", "55")):  # main() reports the Stop
        main(["simulate", str(run / "model.pt"), "--throws", "2", flag, value])
        assert "internal error (Stop" in capsys.readouterr().err
    assert seen[0] == (EXPECTED, [EXPECTED])
    assert seen[1] == (EXPECTED, [dataclasses.replace(EXPECTED, r_ball=0.055)])

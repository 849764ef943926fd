"""Declared task options (issue 15, item 6): ``Task.options_schema``, one line per problem, and the plugins' schemas."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _toy import Toy

import bandprec
from bandprec.tasks import Option

ROOT = Path(__file__).resolve().parents[1]


class Declared(Toy):
    """The toy task with a declared schema of every kind of spec."""

    default_options = {
        "knots": 6, "rate": 0.5, "flag": False, "mode": "a", "grid": [2, 2, 2], "note": None,
        "weights": {"goal": 1.0, "hold": 0.0}, "range": [0.0, 1.0],
    }
    options_schema = {
        "knots": Option(int, low=1, high=100),
        "rate": Option(float, above=0.0),
        "flag": Option(bool),
        "mode": Option(str, choices=("a", "b")),
        "grid": Option(list, length=3, item=Option(int, low=1)),
        "note": Option(str, none=True),
        "weights": Option(dict, fields={"goal": Option(float, low=0.0), "hold": Option(float, low=0.0)}, optional=("hold",)),
        "range": Option(list, length=2, item=Option(float), check=lambda v: None if v[0] < v[1] else "must be increasing"),
    }


def problems(**options: object) -> list[str]:
    with pytest.raises(ValueError) as info:
        Declared(**options)
    return str(info.value).splitlines()


def test_every_problem_is_one_line_naming_its_option():
    lines = problems(knots="8", rate=0, flag="no", mode="c", grid=[2, 0, "2"], note=3,
                     weights={"goal": -1, "extra": 1}, range=[1.0, 0.0])
    assert lines == [
        "task Declared: knots must be an integer in [1, 100], got '8' (str)",
        "task Declared: rate must be a number > 0, got 0",
        "task Declared: flag must be true or false, got 'no' (str)",
        "task Declared: mode must be one of ['a', 'b'], got 'c'",
        "task Declared: grid[1] must be an integer ≥ 1, got 0",
        "task Declared: grid[2] must be an integer ≥ 1, got '2' (str)",
        "task Declared: note must be a string, or null, got 3 (int)",
        "task Declared: unknown weights option(s) ['extra']; known: ['goal', 'hold']",
        "task Declared: weights.goal must be a number ≥ 0, got -1",
        "task Declared: range must be increasing",
    ]


@pytest.mark.parametrize("options, pattern", [
    ({"knots": 8.5}, r"knots must be an integer .* got 8.5 \(float\)"),
    ({"knots": True}, r"knots must be an integer .* got True \(bool\)"),  # a bool is not a number
    ({"knots": 10**6}, r"knots must be an integer in \[1, 100\], got 1000000"),
    ({"rate": float("nan")}, r"rate must be a number > 0, got nan"),
    ({"rate": "0.5"}, r"rate must be a number > 0, got '0.5' \(str\)"),
    ({"grid": [1, 2]}, r"grid must be a list of 3 items, got 2 items"),
    ({"grid": "abc"}, r"grid must be a list of 3 items, got 'abc' \(str\)"),
    ({"weights": {}}, r"weights lacks \['goal'\]"),
    ({"weights": [1.0]}, r"weights must be a mapping"),
])
def test_wrong_values_are_refused(options, pattern):
    lines = problems(**options)
    assert len(lines) == 1
    import re

    assert re.search(pattern, lines[0]), lines[0]


def test_valid_values_pass_unchanged():
    task = Declared(knots=3, rate=2, flag=True, mode="b", grid=(1, 2, 3), note="x", weights={"goal": 2}, range=(-1, 1))
    assert task.options["rate"] == 2 and task.options["grid"] == (1, 2, 3) and task.options["weights"] == {"goal": 2}
    assert Declared().options == Declared.default_options


def test_unknown_options_are_listed_with_the_other_problems():
    lines = problems(colour="red", knots=0)
    assert lines[0].startswith("unknown options ['colour'] for task Declared; known: [") and len(lines) == 2
    assert "knots must be an integer in [1, 100], got 0" in lines[1]


def test_a_task_without_schema_is_checked_against_its_defaults_kinds():
    assert Toy(knots=3).options["knots"] == 3  # the toy declares nothing: backward compatible
    with pytest.raises(ValueError, match=r"task Toy: knots must be a number, got '8' \(str\)"):
        Toy(knots="8")
    with pytest.raises(ValueError, match=r"task Toy: knots must be a number, got True \(bool\)"):
        Toy(knots=True)

    class Loose(Toy):
        default_options = {"anything": None, "flag": False, "items": [], "table": {}}

    Loose(anything="x", items=(1,), table={"a": 1})
    with pytest.raises(ValueError, match="flag must be true or false") as info:
        Loose(flag="no", items=3, table=[])
    assert len(str(info.value).splitlines()) == 3


def test_option_specs_merge_declared_and_inferred():
    class Partial(Toy):
        default_options = {"knots": 6, "scale": 1.0}
        options_schema = {"knots": Option(int, low=1)}

    specs = Partial.option_specs()
    assert specs["knots"] == Option(int, low=1) and specs["scale"] == Option(float, finite=False)
    Partial(scale=float("inf"))  # an inferred spec does not require finite numbers (a default may be infinite)


def test_a_train_fraction_must_be_a_number():
    with pytest.raises(ValueError, match=r"torque_limit_fraction must be a number in \[0, 1\), got '0.5' \(str\)"):
        bandprec.default_residuals(torque_limit_fraction="0.5")
    with pytest.raises(ValueError, match="velocity_limit_fraction"):
        bandprec.default_residuals(velocity_limit_fraction=True)
    assert bandprec.default_residuals(0.5, 0.8)[1].fraction == 0.5


# -- the plugins' schemas -----------------------------------------------------------------


def _reaching():
    return pytest.importorskip("bandprec_reaching").Reaching


def _catching():
    return pytest.importorskip("bandprec_catching").Catching


def test_plugins_declare_every_option():
    for cls in (_reaching(), _catching()):
        assert set(cls.options_schema) == set(cls.default_options), cls.__name__
        cls()  # the defaults satisfy the schema


@pytest.mark.parametrize("options, pattern", [
    ({"orientation": "no"}, r"orientation must be true or false, got 'no'"),
    ({"knots": "8"}, r"knots must be an integer in \[1, 2000\], got '8'"),
    ({"knots": 8.5}, r"knots must be an integer in \[1, 2000\], got 8.5"),
    ({"hidden": 0}, r"hidden must be an integer in \[1, 2048\], got 0"),
    ({"sample_margin": "0.1"}, r"sample_margin must be a number in \[0, 0.5\], got '0.1'"),
    ({"test_grid": 0}, r"test_grid must be an integer in \[1, 100\], got 0"),
    ({"activation": "relu"}, r"activation must be one of \['silu', 'tanh', 'leaky_relu'\]"),
    ({"dynamics_weights": {"torque": 1.0}}, r"dynamics_weights lacks \['torque_limit', 'velocity_limit'\]"),
    ({"reach_time": -1.0}, r"reach_time must be a number > 0, or null"),
    ({"frame": 3}, r"frame must be a string, or null, got 3"),
])
def test_reaching_refuses_wrong_options(options, pattern):
    with pytest.raises(ValueError, match=pattern):
        _reaching()(**options)


@pytest.mark.parametrize("options, pattern", [
    ({"knots": 10**6}, r"knots must be an integer in \[1, 2000\], got 1000000"),
    ({"learn_start": "no"}, r"learn_start must be true or false"),
    ({"test_grid": [5, 5, 4, 5, 4, 0]}, r"test_grid\[5\] must be an integer ≥ 1, got 0"),
    ({"test_grid": [100] * 6}, r"test_grid has 1000000000000 states, more than 1000000"),
    ({"weights": {"position": 1000.0}}, r"weights lacks \['mount_clearance', 'rotation', 'shoulder_lift'\]"),
    ({"weights": {"position": 1, "rotation": 1, "shoulder_lift": 1, "mount_clearance": 1, "balance": 1}},
     r"unknown weights option\(s\) \['balance'\]"),
    ({"mount_clearance": {"radius": 0.3}}, r"mount_clearance lacks \['frames', 'height'\]"),
    ({"mount_clearance": {"radius": 0.3, "height": 0.1, "frames": ["nope"]}}, r"mount_clearance.frames: .*no frame 'nope'"),
    ({"scene": {"r_ball": "big"}}, r"scene.r_ball must be a number > 0, got 'big'"),
    ({"scene": {"base_position": [0, 0]}}, r"scene.base_position must be a list of 3 items"),
    ({"shoulder_lift_range": [0.3, -3.0]}, r"shoulder_lift_range must be increasing"),
    ({"blend_max": 0}, r"blend_max must be a number > 0"),
    ({"start_lr_scale": -1}, r"start_lr_scale must be a number ≥ 0"),
])
def test_catching_refuses_wrong_options(options, pattern):
    with pytest.raises(ValueError, match=pattern):
        _catching()(**options)


def test_stored_options_pass_the_schemas():
    """The shipped model's options, the configs' and those of the runs here (if any) are all accepted."""
    import torch

    catching, reaching = _catching(), _reaching()
    import bandprec_catching
    from bandprec_catching.plan.planner import SHIPPED_MODEL

    shipped = torch.load(Path(bandprec_catching.__file__).parent / SHIPPED_MODEL, map_location="cpu", weights_only=True)
    catching(**shipped["task_options"])
    files = sorted((ROOT / "configs").glob("*.json")) + sorted((ROOT / "runs").glob("*/config.json"))
    tasks = {"catching": catching, "reaching": reaching}
    checked = 0
    for path in files:
        data = json.loads(path.read_text())
        name = data.get("task") or ("catching" if path.name.startswith("catching") else "reaching")
        if name in tasks:
            tasks[name](**data.get("task_options", {}))
            checked += 1
    assert checked >= 10

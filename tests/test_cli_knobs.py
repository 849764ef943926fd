"""bandprec train's knobs: --batch-size, --lr, --seed and -o KEY=VALUE task options, typed, checked against the task's
option schema and recorded in config.json; help texts that tell the defaults a run records; errors in CLI words."""

from __future__ import annotations

import json
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bandprec import cli
from bandprec.cli_options import parse_value, task_options
from bandprec.errors import CommandError, ConfigError
from bandprec.tasks import Option
from bandprec.training.config import TrainConfig

TINY = {"task_options": {"knots": 8, "hidden": 8, "test_grid": 2, "reach_time": None}, "workers": 0, "checkpoint_every": 2}


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(TINY))
    return path


def train(tmp_path, tiny, *flags: str) -> dict:
    out = tmp_path / "run"
    code = cli.main(["train", "reaching", "--config", str(tiny), "--out", str(out), "--steps", "1", "--quiet", *flags])
    assert code == 0
    return json.loads((out / "config.json").read_text())


def test_the_knobs_are_recorded_in_the_run_config(tmp_path, tiny):
    config = train(tmp_path, tiny, "--batch-size", "3", "--lr", "0.002", "--seed", "7",
                   "-o", "hidden=5", "--option", "orientation=true", "-o", "activation=tanh", "-o", "reach_time=null")
    config = config.get("config", config)
    assert (config["batch_size"], config["lr"], config["seed"]) == (3, 0.002, 7)
    options = config["task_options"]
    assert (options["hidden"], options["orientation"], options["activation"], options["reach_time"]) == (5, True, "tanh", None)
    assert options["knots"] == 8  # the config file's options stay where -o does not set them


@pytest.mark.parametrize("flag,pattern", [
    ("knots=abc", r"-o knots must be an integer"),
    ("knots=0", r"-o knots must be an integer in \[1,"),
    ("orientation=maybe", r"-o orientation must be true or false"),
    ("activation=relu6", r"-o activation must be one of"),
])
def test_an_option_value_is_checked_against_the_schema(flag, pattern, tmp_path, tiny, capsys):
    assert cli.main(["train", "reaching", "--config", str(tiny), "--out", str(tmp_path / "r"), "-o", flag]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bandprec: error: -o ") and "Traceback" not in err
    assert __import__("re").search(pattern, err), err
    assert not (tmp_path / "r").exists()  # refused before the run starts


@pytest.mark.parametrize("flag,pattern", [("nosuch=1", r"task reaching has no option 'nosuch'; its options: "),
                                          ("knots", r"-o/--option takes KEY=VALUE"),
                                          ("hidden.x=1", r"-o hidden.x: hidden is not a mapping option")])
def test_a_malformed_or_unknown_option_is_refused(flag, pattern, tmp_path, tiny, capsys):
    assert cli.main(["train", "reaching", "--config", str(tiny), "--out", str(tmp_path / "r"), "-o", flag]) == 2
    assert __import__("re").search(pattern, capsys.readouterr().err)


def test_a_mapping_option_takes_one_entry():
    options = task_options("catching", ["weights.position=500", "scene.r_ball=0.0375"], {})
    assert options["weights"]["position"] == 500 and options["weights"]["rotation"] == 33.0  # the others kept
    assert options["scene"] == {"r_ball": 0.0375}
    with pytest.raises(ConfigError, match=r"-o weights.position must be"):
        task_options("catching", ["weights.position=-1"], {})


@pytest.mark.parametrize("flag,value,words", [("--batch-size", "0", "a positive integer"), ("--lr", "-1", "a positive number"),
                                              ("--lr", "nan", "a positive number"), ("--steps", "-3", "a non-negative integer"),
                                              ("--workers", "-1", "a non-negative integer")])
def test_bad_numbers_are_refused_in_the_flags_words(flag, value, words, tmp_path, capsys):
    assert cli.main(["train", "reaching", "--out", str(tmp_path / "r"), flag, value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"bandprec: error: {flag} must be {words}, got {float(value) if flag == '--lr' else int(value)!r}"] \
        or (value == "nan" and len(err) == 1 and err[0].startswith(f"bandprec: error: {flag} must be {words}, got nan"))


@settings(max_examples=30, deadline=None)
@given(st.integers(-10**12, 10**12), st.floats(allow_nan=False, allow_infinity=False), st.text(min_size=1))
def test_values_keep_their_type(n, x, text):
    assert parse_value(str(n), Option(int)) == n and type(parse_value(str(n), Option(int))) is int
    assert parse_value(repr(x), Option(float)) == x
    assert parse_value(text, Option(str)) == text  # a string option takes the text as it is, digits included
    assert parse_value(json.dumps([n, x]), Option(list)) == [n, x]


def test_workers_help_tells_the_recorded_default(capsys):
    """--workers' help says what TrainConfig records: 0 with the compiled kernels, else 1 on ≥ 2 cores."""
    from bandprec._native import kernels

    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--workers WORKERS helper processes for the dynamics backward (default: 0 where the compiled kernels are built" \
        in text
    if kernels.use_compiled():
        assert TrainConfig(task="x").workers == 0
    listed = re.search(r"--batch-size B samples per step \(default: the task's: ([^)]*)\)", text)
    assert listed, text  # every installed task's own default (tests may have registered more tasks)
    assert {"catching 16", "reaching 16"} <= {item.strip() for item in listed.group(1).split(",")}, listed.group(1)
    assert "reaching 0.003" in text  # --lr: the task's own default


def test_show_asks_for_urdf_in_cli_words(tmp_path, monkeypatch, capsys):
    from bandprec import viewer

    def refuse(*args, **kwargs):
        raise ValueError("which URDF holds the meshes of robot 'arm'? pass urdf=")

    monkeypatch.setattr(viewer, "replay_run", refuse)
    assert cli.main(["show", str(tmp_path), "--html", str(tmp_path / "x.html")]) == 2
    err = capsys.readouterr().err
    assert "--urdf FILE" in err and "urdf=" not in err


def test_no_tasks_names_the_plugin_distributions(monkeypatch, capsys):
    from bandprec.tasks import registry

    monkeypatch.setattr(registry, "available_tasks", lambda: {})
    assert cli.main(["tasks"]) == 0
    assert "bandprec-reaching" in capsys.readouterr().out


def test_a_malformed_pair_without_a_task_schema_is_refused():
    with pytest.raises(CommandError, match="KEY=VALUE"):
        task_options("no_such_task", ["=1"], {})

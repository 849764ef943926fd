"""Contact settings and planner inputs (issue 27, item 8 and the low items of the catching plugin).

NaN passes every range comparison (``not nan < 0``), so ``--friction nan`` used to simulate, and report "caught
0.0 %"; every contact and scene setting must be finite, and is refused by name before any work. ``Catcher.plan``
takes any real tolerance (``np.float32(0.02)``) and checks ``iterations``; ``simulate --workers`` is capped at the
usable cores, and says so; a failed ``--json`` write names the file.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import os

import numpy as np
import pytest
import torch
from bandprec_catching import sample_throws
from bandprec_catching.physics.contact import ContactConfig
from bandprec_catching.plan.planner import Catcher
from bandprec_catching.scene import SceneConfig
from hypothesis import given, settings
from hypothesis import strategies as st

from bandprec.cli import main

NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
THROW = ["--position", "1.0", "0.3", "-0.4", "--velocity", "0.0", "0.0", "4.0"]


@pytest.fixture(scope="module")
def shipped() -> Catcher:
    return Catcher.load()


@settings(deadline=None)
@given(field=st.sampled_from([f.name for f in dataclasses.fields(ContactConfig) if f.name not in ("cone", "segments")]),
       value=NON_FINITE)
def test_a_non_finite_contact_setting_is_refused_by_name(field, value):
    with pytest.raises(ValueError, match=rf"contact setting {field} must be a finite number, got {value!r}"):
        ContactConfig(**{field: value})


def test_contact_settings_out_of_range_are_named():
    for field in ("friction", "torsional_friction", "rolling_friction"):
        with pytest.raises(ValueError, match=rf"contact setting {field} must be ≥ 0, got -0.1"):
            ContactConfig(**{field: -0.1})
    with pytest.raises(ValueError, match="segments must be a whole number"):
        ContactConfig(segments=32.5)
    with pytest.raises(ValueError, match="must be a finite number"):
        ContactConfig(friction="0.5")


@settings(deadline=None)
@given(field=st.sampled_from(["bat_offset", "r_major", "r_minor", "r_ball", "ball_mass", 0, 1, 2]), value=NON_FINITE)
def test_a_non_finite_scene_setting_is_refused_by_name(field, value):
    if isinstance(field, int):
        position = [0.2, 0.3, -0.03]
        position[field] = value
        kwargs, name = {"base_position": tuple(position)}, rf"base_position\[{field}\]"
    else:
        kwargs, name = {field: value}, field
    with pytest.raises(ValueError, match=rf"scene setting {name} must be a finite number"):
        SceneConfig(**kwargs)


@pytest.fixture
def no_planning(monkeypatch):
    def refuse(*args: object, **kwargs: object):
        raise AssertionError("the model was loaded before the contact flags were checked")

    monkeypatch.setattr(Catcher, "load", refuse)


@pytest.mark.parametrize("flag", ["--friction", "--restitution", "--ball-radius", "--bat-delay"])
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_contact_flags_are_refused_before_any_work(flag, value, no_planning, capsys):
    for command in (["simulate", "--throws", "2"], ["catch", *THROW]):
        assert main([*command, f"{flag}={value}"]) == 2  # "=": argparse takes a bare -inf for an option
        err = capsys.readouterr().err
        assert err.startswith(f"bandprec: error: {flag} must be a finite number, got {value}"), err


def test_a_negative_friction_is_refused_before_any_work(no_planning, capsys):
    assert main(["simulate", "--throws", "2", "--friction", "-0.5"]) == 2
    assert "contact setting friction must be ≥ 0, got -0.5" in capsys.readouterr().err
    assert main(["catch", *THROW, "--bat-delay", "500"]) == 2  # 0.5 s
    assert "bat_delay must lie within ±0.1 s" in capsys.readouterr().err


def test_plan_takes_any_real_tolerance_and_checks_iterations(shipped):
    throws = sample_throws(3, torch.Generator().manual_seed(2)).numpy()
    p0, v0 = throws[:, :3], throws[:, 3:]
    reference = shipped.plan(p0, v0, refine=False)
    for tolerance in (np.float32(0.02), np.float64(0.02), 0.02):
        plan = shipped.plan(p0, v0, refine=False, tolerance=tolerance)
        np.testing.assert_array_equal(plan.ok, reference.ok)
        assert type(plan.tolerance) is float
    for bad in (True, np.bool_(True), "0.02", None, -0.01, np.nan):
        with pytest.raises(ValueError, match="tolerance must be a non-negative number of metres"):
            shipped.plan(p0, v0, tolerance=bad)
    for bad in (0, -1, 1.5, True, "2", None):
        with pytest.raises(ValueError, match="iterations must be a positive whole number"):
            shipped.plan(p0, v0, refine="network", iterations=bad)
    twice = shipped.plan(p0, v0, refine="network", iterations=np.int64(2))
    assert twice.q.shape == reference.q.shape


def test_simulate_caps_its_workers_at_the_usable_cores(monkeypatch, capsys):
    import bandprec_catching.physics.envelope as envelope
    from bandprec_catching.physics.simulation import usable_cores

    seen = []

    def record(plan, cells, *, workers, **kwargs):
        seen.append(workers)
        raise KeyboardInterrupt  # stop before any simulation

    monkeypatch.setattr(envelope, "simulate_envelope", record)
    cores = usable_cores()
    if hasattr(os, "sched_getaffinity"):
        assert cores == len(os.sched_getaffinity(0))
    main(["simulate", "--throws", "1", "--restitution", "0.3", "--workers", str(cores + 1000)])
    err = capsys.readouterr().err
    assert seen == [cores] and f"--workers {cores + 1000}: {cores} cores are usable here" in err
    assert main(["simulate", "--throws", "1", "--workers", "-1"]) == 2


def test_a_failed_json_write_names_the_file(tmp_path, monkeypatch, capsys):
    pytest.importorskip("mujoco")
    target = tmp_path / "figures.json"

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    assert main(["simulate", "--throws", "1", "--restitution", "0.3", "--workers", "0", "--json", str(target)]) == 2
    err = capsys.readouterr().err
    assert f"\nbandprec: error: writing {target} failed: {os.strerror(errno.ENOSPC)}" in err, err  # after the progress
    assert not target.exists() and list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    assert main(["simulate", "--throws", "1", "--restitution", "0.3", "--workers", "0", "--json", str(target)]) == 0
    assert json.loads(target.read_text())["throws"] == 1

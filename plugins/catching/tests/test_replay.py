"""The catching replay (bandprec_catching.pictures.replay): the scene's objects, the ball's path, the HTML file, stills."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

pytest.importorskip("meshcat", reason="the HTML replay needs the optional meshcat package (pip install 'bandprec[viz]')")

from bandprec_catching.collisions import MOUNT_SIZE
from bandprec_catching.pictures import replay as rp
from bandprec_catching.plan.planner import Catcher

from bandprec import viewer

THROW = ([4.29, 0.22, -0.87], [-3.29, -0.13, 5.75])  # the README's example: caught at the default contact
LINKS = 7


@pytest.fixture(scope="module")
def plan():
    return Catcher.load().plan(np.array([THROW[0]]), np.array([THROW[1]]))


@pytest.fixture(scope="module")
def simulated(plan):
    pytest.importorskip("mujoco", reason="the contact simulation needs MuJoCo (pip install 'bandprec-catching[sim]')")
    from bandprec_catching.physics.simulation import simulate

    return simulate(plan, record=True)


@pytest.fixture(scope="module")
def caught(plan, simulated, tmp_path_factory):
    return rp.replay_html(plan, tmp_path_factory.mktemp("replay") / "caught.html", 0, simulated)


def _objects(commands) -> dict[str, dict]:
    return {c["path"]: c for c in commands if c["type"] == "set_object"}


def _tracks(commands) -> dict[str, dict]:
    (anim,) = [c for c in commands if c["type"] == "set_animation"]
    return {a["path"]: {t["name"]: t for t in a["clip"]["tracks"]} for a in anim["animations"]}


def _color(obj: dict) -> int:
    return obj["object"]["materials"][0]["color"]


def test_a_simulated_catch(plan, simulated, caught):
    assert simulated.verdict[0] == "caught"
    text = caught.path.read_text(encoding="utf-8")
    assert not re.search(r"<script\b[^>]*\bsrc\s*=|<link\b|url\(\s*[\"']?\s*(?:https?:)?//", text, re.I)
    commands = viewer.read_commands(caught.path)
    objects, tracks = _objects(commands), _tracks(commands)
    robot_meshes = [p for p in objects if p.startswith("/meshcat/robot/visuals/")]
    assert len(robot_meshes) == caught.meshes == LINKS and "/meshcat/robot/visuals/forearm_link_0" in robot_meshes
    (mount,) = [c for c in commands if c["type"] == "set_transform" and c["path"] == "/meshcat/robot"]
    np.testing.assert_allclose(np.array(mount["matrix"]).reshape(4, 4).T[:3, 3], plan.scene.base_position)
    pedestal = objects["/meshcat/extras/pedestal/shape"]["object"]["geometries"][0]
    assert (pedestal["width"], pedestal["height"], pedestal["depth"]) == MOUNT_SIZE
    T = plan.q.shape[1]
    assert caught.knots == T + 1  # knot 0 (the start) and the plan's 225 knots
    for link in caught.links:
        assert len(tracks[f"/meshcat/robot/visuals/{link}"][".quaternion"]["keys"]) == T + 1
    assert len(tracks["/meshcat/extras/bat"][".position"]["keys"]) == T + 1  # the torus rides on the bat frame
    # the ball: the flight, then the simulated path (green: caught), to the end of the hold
    times, path = rp._ball_path(plan, 0, simulated.recordings[0])
    ball = tracks["/meshcat/extras/ball"][".position"]["keys"]
    assert len(ball) == len(times)
    np.testing.assert_allclose(ball[-1]["value"], simulated.recordings[0].ball[-1])
    assert caught.duration == pytest.approx(simulated.recordings[0].time[-1])
    assert _color(objects["/meshcat/extras/ball/shape"]) == int(rp.CAUGHT_COLOR[1:], 16)
    assert {"predicted_flight", "simulated_path", "catch_point", "catch_velocity"} <= {p.split("/")[3] for p in objects
                                                                                      if p.startswith("/meshcat/extras/")}


def test_the_planned_ball_flies_then_rides_in_the_bat(plan, tmp_path):
    rep = rp.replay_html(plan, tmp_path / "planned.html", compress=False)
    commands = viewer.read_commands(rep.path)
    ball = _tracks(commands)["/meshcat/extras/ball"][".position"]["keys"]
    times = np.array([k["time"] for k in ball])
    values = np.array([k["value"] for k in ball])
    np.testing.assert_allclose(values[times == plan.t_catch[0]][0], plan.p_catch[0], atol=1e-9)
    seats = rp._seats(plan, 0)
    np.testing.assert_allclose(values[-1], seats[-1], atol=1e-12)  # at rest in the bat at the end
    assert times[-1] == pytest.approx(plan.q.shape[1] * plan.dt)
    assert _color(_objects(commands)["/meshcat/extras/ball/shape"]) == int(rp.PLANNED_COLOR[1:], 16)


def test_a_lost_ball_is_red(plan, simulated, tmp_path):
    lost = dataclasses.replace(simulated, verdict=np.array(["bounced out"]))
    rep = rp.replay_html(plan, tmp_path / "lost.html", 0, lost, compress=False)
    objects = _objects(viewer.read_commands(rep.path))
    assert _color(objects["/meshcat/extras/ball/shape"]) == int(rp.LOST_COLOR[1:], 16)
    assert _color(objects["/meshcat/extras/simulated_path/shape"]) == int(rp.LOST_COLOR[1:], 16)
    assert "simulated: bounced out" in rep.path.read_text()


def test_a_ball_never_near_the_bat_flies_free(plan):
    ball = {o.name: o for o in rp.scene_objects(plan, 0, None, "missed")}["ball"]
    assert ball.color == rp.LOST_COLOR
    T = plan.q.shape[1]
    t = T * plan.dt
    np.testing.assert_allclose(ball.path[-1], plan.p0[0] + plan.v0[0] * t + 0.5 * np.array([0, 0, -9.81]) * t**2)


def test_errors_come_before_any_work(plan, simulated, tmp_path, monkeypatch):
    def no_work(*args, **kwargs):
        raise AssertionError("the meshes were loaded before the arguments were checked")

    monkeypatch.setattr(viewer.pin, "buildModelsFromUrdf", no_work)
    with pytest.raises(ValueError, match="is a directory"):
        rp.replay_html(plan, tmp_path)
    with pytest.raises(ValueError, match="does not exist"):
        rp.replay_html(plan, tmp_path / "no" / "r.html")
    with pytest.raises(ValueError, match="out of range"):
        rp.replay_html(plan, tmp_path / "r.html", 3)
    with pytest.raises(ValueError, match="record=True"):
        rp.replay_html(plan, tmp_path / "r.html", 0, dataclasses.replace(simulated, recordings=[]))
    assert list(tmp_path.iterdir()) == []


def test_replays_of_a_simulation_per_verdict(plan, simulated, tmp_path):
    result = dataclasses.replace(simulated, recordings=[])  # as `bandprec simulate` has it: no recordings
    paths = rp.write_replays(plan, result, tmp_path / "replays", compress=False)
    assert [p.name for p in paths] == ["throw_0000_caught.html"]


def test_stills_show_the_scene_and_change_with_time(plan, caught, tmp_path):
    """A headless Chromium screenshot at t = 0 and at the catch: not blank, and different."""
    if viewer.find_chromium() is None:
        pytest.skip("no Chromium on PATH for the screenshots (Debian: apt-get install chromium)")
    from PIL import Image

    shots = [viewer.screenshot(caught.path, tmp_path / f"{n}.png", t=t, size=(640, 420))
             for n, t in (("start", 0.0), ("catch", float(plan.t_catch[0])))]
    images = [np.asarray(Image.open(s).convert("RGB")) for s in shots]
    for image in images:
        assert image.shape == (420, 640, 3)
        assert len(np.unique(image.reshape(-1, 3), axis=0)) > 50  # meshes, shading, the objects: not blank
    changed = np.abs(images[0].astype(int) - images[1].astype(int)).sum(-1) > 30
    assert changed.mean() > 0.005  # the arm moved (and the caption's time changed)


def test_the_push_on_the_ball_after_the_catch(plan, tmp_path):
    """Arrows of F/m = f̈ − g (eqs. 20–23) at the seat f(q) from the catch knot on, each shown until the next."""
    from bandprec_catching.ball import carried_push

    arrows = rp.push_arrows(plan, 0)
    first = int(np.ceil(plan.t_catch[0] / plan.dt))
    assert [a.name for a in arrows] == [f"push_{k}" for k in range(first, plan.q.shape[1] + 1, rp.PUSH_EVERY)]
    seats = rp._seats(plan, 0)
    push = carried_push(seats, plan.dt)
    for a in arrows:
        k = int(a.name.split("_")[1])
        np.testing.assert_allclose(a.points, [seats[k], seats[k] + rp.PUSH_SCALE * push[k]], atol=1e-12)
        assert a.visible == pytest.approx((k * plan.dt, (k + rp.PUSH_EVERY) * plan.dt))
    # the ball rests on the bat at the end: the push there holds it up against g
    assert push[-1][2] > 0
    names = set(_objects(viewer.read_commands(rp.replay_html(plan, tmp_path / "p.html", compress=False).path)))
    assert {f"/meshcat/extras/{a.name}/shape" for a in arrows} <= names

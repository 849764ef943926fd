"""The HTML replay (bandprec.viewer): self-contained, the robot's meshes and the animation's keyframes inside."""

from __future__ import annotations

import re
import sys

import numpy as np
import pinocchio as pin
import pytest

import bandprec
from bandprec import viewer

meshcat = pytest.importorskip("meshcat", reason="the HTML replay needs the optional meshcat package: pip install 'bandprec[viz]'")

DT = 0.008
T = 20  # knots 1..T after the start
Q0 = np.array([0.0, -1.2, 1.6, -1.97, -1.57, 0.0])
UR10_LINKS = 7  # visual meshes of the UR10 URDF (base, shoulder, upper arm, forearm, three wrists)


def _trajectory(n: int = T) -> np.ndarray:
    return Q0 + np.linspace(0.0, 1.0, n + 1)[1:, None] * np.array([0.8, 0.3, -0.4, 0.5, 0.2, 1.0])


def _extras() -> list[viewer.SceneObject]:
    path = np.array([[1.2, 0.0, 0.8], [0.9, 0.2, 0.6], [0.6, 0.3, 0.4]])
    return [
        viewer.sphere("ball", 0.04, path=path, times=np.array([0.0, 0.08, 0.16])),
        viewer.torus("bat", 0.047, 0.0125, frame="tool0"),
        viewer.polyline("flight", path, radius=0.004),
        viewer.polyline("thin", path),
        viewer.marker("catch_point", path[-1]),
        viewer.arrow("push", path[-1], path[-1] + [0.0, 0.0, 0.15], visible=(0.1, 0.2)),
        viewer.box("pedestal", (0.25, 0.25, 1.0), centre=(0.0, 0.0, -0.5)),
    ]


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "ur10.html"
    return viewer.replay_html(bandprec.model.robots.ur10(), _trajectory(), DT, path, start=Q0, extras=_extras(), title="test")


@pytest.fixture(scope="module")
def commands(replay):
    return viewer.read_commands(replay.path)


def _animation(commands) -> dict[str, dict]:
    (anim,) = [c for c in commands if c["type"] == "set_animation"]
    return {a["path"]: {t["name"]: t for t in a["clip"]["tracks"]} for a in anim["animations"]}


def test_the_file_loads_nothing_from_outside(replay):
    text = replay.path.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>") and "MeshCat.Viewer" in text  # meshcat's viewer, inlined
    assert not re.search(r"<script\b[^>]*\bsrc\s*=", text, re.I)
    assert not re.search(r"<link\b", text, re.I)
    assert not re.search(r"\b(?:src|href)\s*=\s*[\"']?\s*(?:https?:)?//", text, re.I)
    assert not re.search(r"url\(\s*[\"']?\s*(?:https?:)?//", text, re.I)
    assert not re.search(r"@import", text, re.I)
    assert replay.size == replay.path.stat().st_size > 1e6  # the meshes are in it


def test_the_robots_meshes_are_embedded(replay, commands):
    meshes = [c for c in commands if c["type"] == "set_object" and c["path"].startswith("/meshcat/robot/visuals/")]
    assert len(meshes) == replay.meshes == UR10_LINKS
    assert {c["object"]["object"]["type"] for c in meshes} == {"_meshfile_object"}
    assert all("<COLLADA" in c["object"]["object"]["data"] for c in meshes)  # the DAE files themselves
    assert "/meshcat/robot/visuals/forearm_link_0" in {c["path"] for c in meshes}
    assert replay.links == ("base_link_0", "shoulder_link_0", "upper_arm_link_0", "forearm_link_0",
                            "wrist_1_link_0", "wrist_2_link_0", "wrist_3_link_0")


def test_one_keyframe_per_knot_and_link_at_the_knot_times(replay, commands):
    tracks = _animation(commands)
    assert replay.knots == T + 1 and replay.duration == pytest.approx(0.2)  # the arrow shows until 0.2 s > T·dt
    for link in replay.links:
        track = tracks[f"/meshcat/robot/visuals/{link}"]
        for name in (".position", ".quaternion"):
            times = [k["time"] for k in track[name]["keys"]]
            np.testing.assert_allclose(times, DT * np.arange(T + 1))
    # the last keyframe of the wrist is Pinocchio's placement of its mesh at the last knot
    model, visual = pin.buildModelsFromUrdf(str(bandprec.model.robots.ur10_urdf()), package_dirs=[str(
        bandprec.model.robots.example_robot_data_dir())], geometry_types=pin.GeometryType.VISUAL)
    data, gdata = model.createData(), pin.GeometryData(visual)
    pin.updateGeometryPlacements(model, data, visual, gdata, _trajectory()[-1])
    last = tracks["/meshcat/robot/visuals/wrist_3_link_0"][".position"]["keys"][-1]["value"]
    np.testing.assert_allclose(last, gdata.oMg[visual.getGeometryId("wrist_3_link_0")].translation, atol=1e-12)


def test_the_objects_move_ride_and_show(commands):
    tracks = _animation(commands)
    ball = tracks["/meshcat/extras/ball"][".position"]["keys"]
    assert [k["time"] for k in ball] == [0.0, 0.08, 0.16]
    np.testing.assert_allclose(ball[-1]["value"], [0.6, 0.3, 0.4])
    bat = tracks["/meshcat/extras/bat"][".position"]["keys"]  # rides on tool0: a keyframe per knot
    assert len(bat) == T + 1
    robot = bandprec.model.robots.ur10()
    pin.framesForwardKinematics(robot.model, robot.data, _trajectory()[-1])
    np.testing.assert_allclose(bat[-1]["value"], robot.data.oMf[robot.frame_id("tool0")].translation, atol=1e-12)
    shown = [(k["time"], k["value"]) for k in tracks["/meshcat/extras/push"][".visible"]["keys"]]
    assert shown == [(0.0, False), (0.1, True), (0.2, False)]
    shapes = {c["path"] for c in commands if c["type"] == "set_object" and c["path"].startswith("/meshcat/extras/")}
    assert shapes == {f"/meshcat/extras/{o.name}/shape" for o in _extras()}


def test_trajectories_play_one_after_another(tmp_path):
    q = np.stack([_trajectory(10), _trajectory(10)[::-1]])
    rep = viewer.replay_html(bandprec.model.robots.ur10(), q, DT, tmp_path / "two.html", start=Q0, gap=0.04, compress=False)
    assert rep.knots == 2 * 11 + 4  # 4 poses of the joint-space move in the 0.04 s gap
    assert rep.duration == pytest.approx(2 * 10 * DT + 0.04)
    assert viewer.segment_starts([11, 11], DT, 0.04) == pytest.approx([0.0, 10 * DT + 0.04])
    text = (tmp_path / "two.html").read_text()
    assert '"compressed": false' in text and len(viewer.read_commands(tmp_path / "two.html")) > UR10_LINKS


def test_a_mounted_robot_keeps_its_mount(tmp_path):
    model = pin.Model(bandprec.model.robots.ur10().model)
    mount = pin.SE3(np.eye(3), np.array([0.2, 0.3, -0.03]))
    model.jointPlacements[1] = mount * model.jointPlacements[1]
    rep = viewer.replay_html(model, _trajectory(3), DT, tmp_path / "mounted.html", urdf=bandprec.model.robots.ur10_urdf(),
                             compress=False)
    (root,) = [c for c in viewer.read_commands(rep.path) if c["type"] == "set_transform" and c["path"] == "/meshcat/robot"]
    np.testing.assert_allclose(np.array(root["matrix"]).reshape(4, 4).T[:3, 3], [0.2, 0.3, -0.03])


def test_output_path_errors_come_before_any_work(tmp_path, monkeypatch):
    def no_work(*args, **kwargs):
        raise AssertionError("the meshes were loaded before the output path was checked")

    monkeypatch.setattr(viewer.pin, "buildModelsFromUrdf", no_work)
    robot = bandprec.model.robots.ur10()
    with pytest.raises(ValueError, match="is a directory"):
        viewer.replay_html(robot, _trajectory(), DT, tmp_path)
    with pytest.raises(ValueError, match="does not exist"):
        viewer.replay_html(robot, _trajectory(), DT, tmp_path / "missing" / "r.html")
    assert list(tmp_path.iterdir()) == []


def test_bad_inputs_are_refused(tmp_path):
    robot = bandprec.model.robots.ur10()
    with pytest.raises(ValueError, match="D = 6"):
        viewer.replay_html(robot, np.zeros((5, 7)), DT, tmp_path / "r.html")
    with pytest.raises(ValueError, match="dt"):
        viewer.replay_html(robot, _trajectory(), 0.0, tmp_path / "r.html")
    with pytest.raises(ValueError, match="no frame"):
        viewer.replay_html(robot, _trajectory(), DT, tmp_path / "r.html", extras=[viewer.torus("t", 0.05, 0.01, frame="nope")])
    with pytest.raises(ValueError, match="distinct names"):
        viewer.replay_html(robot, _trajectory(), DT, tmp_path / "r.html", extras=[viewer.marker("a", (0, 0, 0))] * 2)
    with pytest.raises(ValueError, match="pass urdf="):
        viewer.replay_html(pin.Model(), _trajectory(), DT, tmp_path / "r.html")
    with pytest.raises(ValueError, match="increasing"):
        viewer.sphere("b", 0.04, path=np.zeros((2, 3)), times=np.array([0.1, 0.1]))
    with pytest.raises(ValueError, match="colour"):
        viewer.marker("m", (0, 0, 0), color="red")
    with pytest.raises(ValueError, match="not both"):
        viewer.SceneObject("x", "sphere", (0.1,), frame="tool0", path=np.zeros((1, 3)), times=np.zeros(1))
    assert not (tmp_path / "r.html").exists()


def test_missing_meshcat_is_a_clear_import_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "meshcat", None)  # import meshcat now fails
    with pytest.raises(ImportError, match=re.escape("pip install 'bandprec[viz]'")):
        viewer.replay_html(bandprec.model.robots.ur10(), _trajectory(), DT, tmp_path / "r.html")


def test_replay_of_a_runs_test_set(tmp_path):
    from bandprec.training.train import resolve_config, train

    config = resolve_config({"task": "reaching", "steps": 1, "workers": 0, "lr_schedule": "step",
                             "task_options": {"knots": 8, "hidden": 8, "test_grid": 2, "reach_time": None}})
    train(config, tmp_path / "run", progress=False, tensorboard=False)
    rep = viewer.replay_run(tmp_path / "run", tmp_path / "show.html", count=3, gap=0.0, compress=False)
    assert rep.knots == 3 * 9 and rep.meshes == UR10_LINKS
    assert "reaching: 3 test-set trajectories" in rep.path.read_text()


def test_the_docs_example_runs(tmp_path, monkeypatch):
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "viewer.md").read_text()
    snippet = re.search(r"```python\n(.*?)```", text, flags=re.S).group(1)
    monkeypatch.chdir(tmp_path)
    scope: dict = {"__name__": "__docs__"}
    exec(compile(snippet, "docs/viewer.md", "exec"), scope)
    assert scope["replay"].meshes == UR10_LINKS and (tmp_path / "replay.html").is_file()

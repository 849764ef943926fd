"""Joint trajectories replayed on the robot's meshes: :func:`replay_html` turns the knots into a meshcat
animation (one keyframe per knot and link), adds the task's objects and writes the offline page."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from bandprec.model.robot import Robot
from bandprec.training.atomic import write_atomic
from bandprec.viewer.objects import Camera, SceneObject, translation
from bandprec.viewer.page import OfflineWindow, check_output_path, require_meshcat
from bandprec.viewer.shapes import add_object
from bandprec.viewer.urdf import base_offset, frame_id, joint_map, load_visuals, robot_model, robot_name

__all__ = ["Replay", "replay_html", "segment_starts"]


@dataclass(frozen=True)
class Replay:
    """What :func:`replay_html` wrote."""

    path: Path
    duration: float  #: s, the clip's length
    knots: int  #: robot poses in the clip (keyframes of each link)
    meshes: int  #: the robot's mesh objects embedded
    links: tuple[str, ...]  #: names of the robot's visual geometry objects
    size: int  #: bytes of the file


def segment_starts(lengths: Sequence[int], dt: float, gap: float) -> list[float]:
    """Start times of consecutive trajectories of ``lengths`` knots (knot 0 included) with ``gap`` s between
    them (at least one knot spacing)."""
    starts, t = [], 0.0
    for n in lengths:
        starts.append(t)
        t += (n - 1) * dt + max(gap, dt)
    return starts


def replay_html(
    robot: Robot | pin.Model | str | os.PathLike[str],
    trajectories: np.ndarray | Sequence[np.ndarray],
    dt: float,
    path: str | os.PathLike[str],
    *,
    start: np.ndarray | None = None,
    extras: Sequence[SceneObject] = (),
    urdf: str | os.PathLike[str] | None = None,
    package_dirs: Sequence[str | os.PathLike[str]] | None = None,
    gap: float = 0.5,
    camera: Camera | None = None,
    floor: float = 0.0,
    title: str = "",
    play: bool = True,
    compress: bool = True,
) -> Replay:
    """Write an HTML replay of joint trajectories on the robot's meshes to ``path``; returns a :class:`Replay`.

    ``robot``: a :class:`~bandprec.Robot` or ``pinocchio.Model`` (its kinematics, e.g. a robot on a
    mount, are used; its meshes come from ``urdf``, by default the URDF of the ready-made UR10 or
    Panda its name starts with), or the path of a URDF. ``trajectories``: ``[T, D]``, ``[N, T, D]``
    or a list of ``[T_i, D]`` knots at spacing ``dt``, played one after another, ``gap`` s apart
    (the robot moves between them in joint space); ``start`` ``[D]`` or ``[N, D]`` is prepended to
    each as knot 0 (at t = 0). ``extras``: the task's objects (:class:`SceneObject`, times from the
    start of the replay). ``floor``: the height of meshcat's grid. ``compress``: gzip the scene
    inside the file (about a third of the size: 4.7 MB against 13 MB for the UR10; the browser unpacks it with
    ``DecompressionStream``). ``package_dirs``: where ``package://`` mesh paths are found
    (default: example-robot-data's share folder).
    """
    out = check_output_path(path)
    mc = require_meshcat()
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if gap < 0:
        raise ValueError(f"gap must be ≥ 0, got {gap}")
    model, urdf_path = robot_model(robot, urdf)
    knots = _knots(trajectories, start, model.nq)
    names = [o.name for o in extras]
    if len(set(names)) != len(names):
        raise ValueError(f"scene objects need distinct names, got {names}")
    frames = {o.frame for o in extras if o.frame is not None}
    frame_ids = {f: frame_id(model, f) for f in frames}

    urdf_model, visual = load_visuals(urdf_path, package_dirs)
    to_urdf = joint_map(model, urdf_model)
    offset = base_offset(model, urdf_model)

    window = OfflineWindow()
    vis = mc.visualizer.Visualizer(window=window)
    from pinocchio.visualize import MeshcatVisualizer

    viz = MeshcatVisualizer(urdf_model, None, visual)
    viz.initViewer(viewer=vis, open=False)
    viz.loadViewerModel(rootNodeName="robot")
    vis["robot"].set_transform(offset.homogeneous)
    vis["/Background"].set_property("top_color", [0.96, 0.96, 0.98])
    vis["/Background"].set_property("bottom_color", [0.72, 0.76, 0.82])
    vis["/Grid"].set_transform(translation([0.0, 0.0, floor]))
    ground = mc.geometry.MeshBasicMaterial(color=0xE4E7EC)  # unlit: a flat, light floor
    vis["floor"].set_object(mc.geometry.Box([12.0, 12.0, 0.002]), ground)
    vis["floor"].set_transform(translation([0.0, 0.0, floor - 0.002]))
    vis["/Axes"].set_property("visible", False)

    # the robot: one pose per knot, the trajectories one after another
    times, qs = _timeline(knots, dt, gap)
    urdf_data, data = urdf_model.createData(), model.createData()
    anim = mc.animation.Animation(default_framerate=1)  # keyframe times in seconds
    nodes = [(g, viz.getViewerNodeName(g, pin.GeometryType.VISUAL), np.asarray(g.meshScale)) for g in visual.geometryObjects]
    frame_poses: dict[str, list[np.ndarray]] = {f: [] for f in frames}
    visual_data = pin.GeometryData(visual)
    for t, q in zip(times, qs):
        pin.updateGeometryPlacements(urdf_model, urdf_data, visual, visual_data, to_urdf(q))
        frame = anim.at_frame(vis, float(t))
        for k, (_g, node, scale) in enumerate(nodes):
            frame[node].set_transform(_scaled(visual_data.oMg[k].homogeneous, scale))
        if frames:
            pin.framesForwardKinematics(model, data, q)
            for f in frames:
                frame_poses[f].append(data.oMf[frame_ids[f]].homogeneous.copy())
    viz.display(to_urdf(qs[0]))  # the first pose, shown before the animation starts

    duration = float(times[-1])
    for obj in extras:
        duration = max(duration, add_object(mc, vis, anim, obj, times, frame_poses))
    vis.set_animation(anim, play=play, repetitions=1)
    window.options = {
        "title": title or f"{robot_name(robot, model)} replay",
        "camera": dataclasses.asdict(camera or _default_camera(qs, model, data, extras)),
        "compress": compress,
    }
    text = vis.static_html()
    write_atomic(out, text.encode("utf-8"))
    meshes = sum(1 for _g, node, _s in nodes if window.has_object(f"/meshcat/{node}"))
    return Replay(out, duration, len(times), meshes, tuple(g.name for g, _n, _s in nodes), out.stat().st_size)


def _scaled(m: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """The pose ``m`` with its rotation columns scaled by ``scale`` (a mesh's scale)."""
    out = m.copy()
    out[:3, :3] = m[:3, :3] * scale[None, :]
    return out


def _knots(trajectories: np.ndarray | Sequence[np.ndarray], start: np.ndarray | None, dof: int) -> list[np.ndarray]:
    """The trajectories as a list of ``[T_i, D]`` float64 arrays, ``start`` prepended."""
    if isinstance(trajectories, np.ndarray) or hasattr(trajectories, "numpy"):
        arr = np.asarray(trajectories, dtype=np.float64)
        items = [arr] if arr.ndim == 2 else list(arr) if arr.ndim == 3 else None
        if items is None:
            raise ValueError(f"trajectories must be [T, D], [N, T, D] or a list of [T, D], got shape {arr.shape}")
    else:
        items = [np.asarray(t, dtype=np.float64) for t in trajectories]
    if not items:
        raise ValueError("no trajectory to replay")
    if start is not None:
        s = np.asarray(start, dtype=np.float64)
        s = np.broadcast_to(s, (len(items), dof)) if s.shape == (dof,) else s
        if s.shape != (len(items), dof):
            raise ValueError(f"start must be [D] or [N, D] with D = {dof} and N = {len(items)}, got {np.shape(start)}")
        items = [np.concatenate([s[i][None], q], axis=0) if q.ndim == 2 else q for i, q in enumerate(items)]
    for i, q in enumerate(items):
        if q.ndim != 2 or q.shape[1] != dof or len(q) < 1:
            raise ValueError(f"trajectory {i} must be [T, D] with D = {dof} (the robot's joints), got {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError(f"trajectory {i} is not finite")
    return items


def _timeline(knots: list[np.ndarray], dt: float, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Times and configurations of every pose: each trajectory's knots, and between two trajectories
    a joint-space move from the last knot to the next first one at the knot spacing."""
    starts = segment_starts([len(q) for q in knots], dt, gap)
    times, qs = [], []
    for i, (t0, q) in enumerate(zip(starts, knots)):
        times.append(t0 + dt * np.arange(len(q)))
        qs.append(q)
        if i + 1 < len(knots):
            steps = max(1, int(round((starts[i + 1] - times[-1][-1]) / dt)))
            u = (np.arange(1, steps) / steps)[:, None]
            times.append(times[-1][-1] + u[:, 0] * (starts[i + 1] - times[-1][-1]))
            qs.append(q[-1] * (1 - u) + knots[i + 1][0] * u)
    return np.concatenate(times), np.concatenate(qs)


def _default_camera(qs: np.ndarray, model: pin.Model, data: pin.Data, extras: Sequence[SceneObject]) -> Camera:
    """A view from the front left and above, onto the middle of the joints' positions and the objects."""
    points = []
    for q in qs[:: max(1, len(qs) // 20)]:
        pin.forwardKinematics(model, data, q)
        points += [data.oMi[j].translation.copy() for j in range(1, model.njoints)]
    for obj in extras:
        if obj.placement is not None and obj.frame is None:
            points.append(obj.placement[:3, 3])
    points = np.array(points)
    lo, hi = points.min(0), points.max(0)
    target = (lo + hi) / 2
    radius = max(0.6, float(np.linalg.norm(hi - lo)) / 2)
    direction = np.array([0.5, -1.0, 0.45])
    position = target + 2.9 * radius * direction / np.linalg.norm(direction)  # the sphere of radius fills the 40° view
    return Camera(tuple(position.round(4).tolist()), tuple(target.round(4).tolist()))


"""Interactive 3-D replays: one self-contained, offline HTML file that plays joint trajectories on the robot's meshes.

``replay_html(robot, q, dt, "replay.html")`` loads the robot's visual meshes from its URDF
(Pinocchio's ``buildModelsFromUrdf`` and ``pinocchio.visualize.MeshcatVisualizer``), turns
the trajectory into a meshcat animation (``meshcat.animation.Animation``, one keyframe per
knot and link) and writes the scene with meshcat's viewer (its JavaScript inlined, the
meshes embedded) as a single HTML file: no server, no network. The scene is kept by an
in-process stand-in for meshcat's server window (no subprocess, no ports), whose
``static_html()`` packs it into the page. The file plays in real time and meshcat's
"Animations" panel (top right) pauses, resets and scrubs it; the space bar plays and pauses.
``#t=0.8`` after the file's URL shows the scene paused at 0.8 s, ``#t=0.8&gui=0&grid=0``
without the controls and the grid (for stills, see ``benchmarks/render_stills.py``).

A task adds its own objects as :class:`SceneObject`: spheres, boxes, tori, polylines and
arrows, static, moving along a path, or riding on a robot frame. Needs the optional
``meshcat`` package (``pip install 'bandprec[viz]'``), imported only where it is needed.

Modules: :mod:`~bandprec.viewer.objects` (scene objects, camera), :mod:`~bandprec.viewer.shapes`
(their meshes and keyframes), :mod:`~bandprec.viewer.urdf` (the robot's meshes), :mod:`~bandprec.viewer.page`
(the offline page), :mod:`~bandprec.viewer.replay` (:func:`replay_html`), :mod:`~bandprec.viewer.runs`
(:func:`replay_run`), :mod:`~bandprec.viewer.screenshot` (stills).
"""

from __future__ import annotations

import pinocchio as pin  # noqa: F401  (tests patch ``viewer.pin.buildModelsFromUrdf``)

from bandprec.viewer.objects import KINDS, Camera, SceneObject, arrow, box, marker, polyline, sphere, torus
from bandprec.viewer.page import check_output_path, read_commands, require_meshcat
from bandprec.viewer.replay import Replay, replay_html, segment_starts
from bandprec.viewer.runs import replay_run
from bandprec.viewer.screenshot import find_chromium, screenshot

__all__ = [
    "KINDS",
    "Camera",
    "Replay",
    "SceneObject",
    "arrow",
    "box",
    "check_output_path",
    "find_chromium",
    "marker",
    "polyline",
    "read_commands",
    "replay_html",
    "replay_run",
    "require_meshcat",
    "screenshot",
    "segment_starts",
    "sphere",
    "torus",
]

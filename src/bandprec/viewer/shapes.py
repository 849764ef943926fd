"""A :class:`~bandprec.viewer.objects.SceneObject` drawn in a meshcat scene: its geometry (the triangle
meshes of tori, tubes and arrows), its material, and its keyframes in the replay's animation."""

from __future__ import annotations

import math
from types import ModuleType
from typing import Any

import numpy as np

from bandprec.viewer.objects import SceneObject, hex_color

__all__ = ["add_object", "arrow_mesh", "torus_mesh", "tube_mesh"]


def _material(mc: ModuleType, obj: SceneObject) -> Any:
    """The object's Phong material: its colour and opacity."""
    return mc.geometry.MeshPhongMaterial(color=hex_color(obj.color), opacity=obj.opacity, transparent=obj.opacity < 1)


def add_object(
    mc: ModuleType, vis: Any, anim: Any, obj: SceneObject, times: np.ndarray, frame_poses: dict[str, list[np.ndarray]]
) -> float:
    """Put one scene object into the scene and the animation; returns the last time it animates."""
    g = mc.geometry
    node = vis["extras"][obj.name]
    kind, size = obj.kind, obj.size
    if kind == "sphere":
        geometry = g.Sphere(size[0])
    elif kind == "box":
        geometry = g.Box(list(size))
    elif kind == "torus":
        geometry = g.TriangularMeshGeometry(*torus_mesh(size[0], size[1]))
    elif kind == "arrow":
        geometry = g.TriangularMeshGeometry(*arrow_mesh(obj.points[0], obj.points[1], size[0]))
    elif size[0] > 0:
        geometry = g.TriangularMeshGeometry(*tube_mesh(obj.points, size[0]))
    else:
        geometry = None
        line = g.Line(g.PointsGeometry(obj.points.T.astype(np.float32)), g.LineBasicMaterial(color=hex_color(obj.color)))
        node["shape"].set_object(line)
    if geometry is not None:
        node["shape"].set_object(geometry, _material(mc, obj))
    local = np.eye(4) if obj.placement is None else obj.placement
    end = 0.0
    if obj.frame is not None:
        poses = frame_poses[obj.frame]
        node.set_transform(poses[0] @ local)
        for t, pose in zip(times, poses):
            anim.at_frame(vis, float(t))["extras"][obj.name].set_transform(pose @ local)
        end = float(times[-1])
    elif obj.path is not None:
        first = local.copy()
        first[:3, 3] += obj.path[0]
        node.set_transform(first)
        for t, p in zip(obj.times, obj.path):
            pose = local.copy()
            pose[:3, 3] += p
            anim.at_frame(vis, float(t))["extras"][obj.name].set_transform(pose)
        end = float(obj.times[-1])
    else:
        node.set_transform(local)
    if obj.visible is not None:
        t0, t1 = obj.visible
        node.set_property("visible", t0 <= 0.0 < t1)
        keys = [(0.0, t0 <= 0.0 < t1)] + [(t, t == t0) for t in (t0, t1) if t > 0]
        for t, shown in keys:
            anim.at_frame(vis, float(t))["extras"][obj.name].set_property("visible", "boolean", bool(shown))
        end = max(end, t1)
    return end


def torus_mesh(r_major: float, r_minor: float, n: int = 48, m: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a torus about the z axis."""
    u = np.linspace(0, 2 * math.pi, n, endpoint=False)[:, None]
    v = np.linspace(0, 2 * math.pi, m, endpoint=False)[None, :]
    ring = r_major + r_minor * np.cos(v)
    vertices = np.stack([ring * np.cos(u), ring * np.sin(u), r_minor * np.sin(v) + 0 * u], axis=-1).reshape(-1, 3)
    return vertices, _grid_faces(n, m, closed=True)


def _grid_faces(n: int, m: int, closed: bool) -> np.ndarray:
    """Two triangles per cell of an n × m grid of vertices (rows wrap if ``closed``, columns always wrap)."""
    faces = []
    rows = n if closed else n - 1
    for i in range(rows):
        i2 = (i + 1) % n
        for j in range(m):
            j2 = (j + 1) % m
            a, b, c, d = i * m + j, i2 * m + j, i2 * m + j2, i * m + j2
            faces += [(a, b, c), (a, c, d)]
    return np.array(faces, dtype=np.uint32)


def _normals(tangents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to each tangent, turning as little as possible along the path."""
    seed = np.array([0.0, 0.0, 1.0]) if abs(tangents[0][2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n1, n2 = [], []
    a = np.cross(tangents[0], seed)
    for t in tangents:
        a = a - (a @ t) * t
        a = a / np.linalg.norm(a) if np.linalg.norm(a) > 1e-12 else np.cross(t, seed) / np.linalg.norm(np.cross(t, seed))
        n1.append(a)
        n2.append(np.cross(t, a))
    return np.array(n1), np.array(n2)


def tube_mesh(points: np.ndarray, radius: float, m: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """A tube of ``radius`` through ``points`` (consecutive duplicates dropped)."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
    p = points[keep]
    if len(p) < 2:
        p = np.vstack([points[0], points[0] + [1e-6, 0, 0]])
    d = np.gradient(p, axis=0)
    tangents = d / np.linalg.norm(d, axis=1, keepdims=True)
    n1, n2 = _normals(tangents)
    v = np.linspace(0, 2 * math.pi, m, endpoint=False)
    ring = np.cos(v)[None, :, None] * n1[:, None, :] + np.sin(v)[None, :, None] * n2[:, None, :]
    vertices = (p[:, None, :] + radius * ring).reshape(-1, 3)
    return vertices, _grid_faces(len(p), m, closed=False)


def arrow_mesh(start: np.ndarray, tip: np.ndarray, radius: float, m: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A shaft (cylinder of ``radius``) and a head (cone of 3·radius, 9·radius long at most 40 % of the arrow)."""
    axis = tip - start
    length = float(np.linalg.norm(axis))
    t = axis / length
    n1, n2 = (x[0] for x in _normals(t[None]))
    head = min(9 * radius, 0.4 * length)
    neck = tip - head * t
    v = np.linspace(0, 2 * math.pi, m, endpoint=False)
    ring = np.cos(v)[:, None] * n1 + np.sin(v)[:, None] * n2
    vertices = np.vstack([start + radius * ring, neck + radius * ring, neck + 3 * radius * ring, tip, start])
    faces = []
    for j in range(m):
        j2 = (j + 1) % m
        faces += [(j, m + j, m + j2), (j, m + j2, j2)]  # shaft
        faces += [(2 * m + j, 3 * m, 2 * m + j2)]  # head
        faces += [(3 * m + 1, j2, j)]  # the shaft's end cap
        faces += [(m + j, 2 * m + j, 2 * m + j2), (m + j, 2 * m + j2, m + j2)]  # the head's underside
    return vertices, np.array(faces, dtype=np.uint32)

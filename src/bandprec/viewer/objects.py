"""What a replay shows besides the robot: :class:`SceneObject` (spheres, boxes, tori, polylines, arrows),
its constructors, the start :class:`Camera`, and colours and poses in meshcat's terms."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "KINDS",
    "Camera",
    "Color",
    "SceneObject",
    "arrow",
    "box",
    "hex_color",
    "marker",
    "polyline",
    "sphere",
    "torus",
    "translation",
]

#: The shapes a :class:`SceneObject` can have.
KINDS = ("sphere", "box", "torus", "polyline", "arrow")
_SIZES = {"sphere": 1, "box": 3, "torus": 2, "polyline": 1, "arrow": 1}

Color = str | Sequence[float]


@dataclass(frozen=True)
class SceneObject:
    """An object added to a replay (world frame, SI units, times in s from the start of the replay).

    ``kind`` and ``size``: ``"sphere"`` (radius), ``"box"`` (x, y, z edge lengths), ``"torus"``
    (r_major, r_minor; in the xy plane of its pose, about its z axis), ``"polyline"`` (``points``
    ``[K, 3]``; size: the tube radius, 0 for a one-pixel line), ``"arrow"`` (``points`` = start
    and tip; size: the shaft radius).

    Its pose is ``placement`` (4×4, default identity), relative to the robot frame ``frame`` if
    one is named (the object rides on it), or moved to the positions ``path`` ``[K, 3]`` at
    ``times`` ``[K]`` (its translation animated, linear in between). ``visible`` = (t0, t1)
    shows it only within that time window.
    """

    name: str
    kind: str
    size: tuple[float, ...]
    color: Color = "#808080"
    opacity: float = 1.0
    placement: np.ndarray | None = None
    frame: str | None = None
    path: np.ndarray | None = None
    times: np.ndarray | None = None
    points: np.ndarray | None = None
    visible: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name:
            raise ValueError(f"a scene object needs a name without '/', got {self.name!r}")
        if self.kind not in KINDS:
            raise ValueError(f"{self.name}: kind must be one of {KINDS}, got {self.kind!r}")
        size = tuple(float(s) for s in np.atleast_1d(self.size))
        if len(size) != _SIZES[self.kind] or not all(math.isfinite(s) and s >= 0 for s in size):
            raise ValueError(f"{self.name}: a {self.kind} takes {_SIZES[self.kind]} non-negative size(s), got {self.size!r}")
        if self.kind != "polyline" and min(size) <= 0:
            raise ValueError(f"{self.name}: a {self.kind}'s size must be positive, got {size}")
        object.__setattr__(self, "size", size)
        _rgb(self.color)  # checks it
        if not 0.0 < self.opacity <= 1.0:
            raise ValueError(f"{self.name}: opacity must lie in (0, 1], got {self.opacity}")
        if self.placement is not None:
            m = np.asarray(self.placement, dtype=np.float64)
            if m.shape != (4, 4) or not np.isfinite(m).all():
                raise ValueError(f"{self.name}: placement must be a finite 4×4 matrix, got shape {m.shape}")
            object.__setattr__(self, "placement", m)
        if self.path is not None:
            if self.frame is not None:
                raise ValueError(f"{self.name}: an object rides on a frame or moves along a path, not both")
            p = np.asarray(self.path, dtype=np.float64)
            t = None if self.times is None else np.asarray(self.times, dtype=np.float64).reshape(-1)
            if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or t is None or t.shape != (len(p),):
                raise ValueError(f"{self.name}: path must be [K, 3] with times [K], got {p.shape} and "
                                 f"{None if t is None else t.shape}")
            if not (np.isfinite(p).all() and np.isfinite(t).all()) or (np.diff(t) <= 0).any() or t[0] < 0:
                raise ValueError(f"{self.name}: path and times must be finite, times ≥ 0 and increasing")
            object.__setattr__(self, "path", p)
            object.__setattr__(self, "times", t)
        elif self.times is not None:
            raise ValueError(f"{self.name}: times without a path")
        if self.kind in ("polyline", "arrow"):
            pts = None if self.points is None else np.asarray(self.points, dtype=np.float64)
            need = 2
            if pts is None or pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < need or not np.isfinite(pts).all():
                raise ValueError(f"{self.name}: a {self.kind} needs finite points [K ≥ 2, 3]")
            if self.kind == "arrow" and (len(pts) != 2 or np.linalg.norm(pts[1] - pts[0]) == 0):
                raise ValueError(f"{self.name}: an arrow needs two distinct points, start and tip")
            object.__setattr__(self, "points", pts)
        if self.visible is not None:
            t0, t1 = (float(v) for v in self.visible)
            if not (0 <= t0 < t1 < math.inf):
                raise ValueError(f"{self.name}: visible must be a finite window (t0, t1) with 0 ≤ t0 < t1, got {self.visible}")
            object.__setattr__(self, "visible", (t0, t1))

    def shifted(self, offset: float) -> SceneObject:
        """The same object with its times (path, visibility) shifted by ``offset`` seconds."""
        times = None if self.times is None else self.times + offset
        visible = None if self.visible is None else (self.visible[0] + offset, self.visible[1] + offset)
        return dataclasses.replace(self, times=times, visible=visible)


def sphere(name: str, radius: float, color: Color = "#ff8c00", *, position: Sequence[float] | None = None,
           path: np.ndarray | None = None, times: np.ndarray | None = None, frame: str | None = None,
           opacity: float = 1.0, visible: tuple[float, float] | None = None) -> SceneObject:
    """A sphere at ``position`` (or relative to ``frame``), or moving along ``path`` at ``times``."""
    return SceneObject(name, "sphere", (radius,), color, opacity, translation(position), frame, path, times, None, visible)


def marker(name: str, position: Sequence[float], color: Color = "#1e90ff", radius: float = 0.015,
           opacity: float = 0.6) -> SceneObject:
    """A point marker: a small translucent sphere at ``position``."""
    return sphere(name, radius, color, position=position, opacity=opacity)


def box(name: str, size: Sequence[float], color: Color = "#a0a0a0", *, placement: np.ndarray | None = None,
        centre: Sequence[float] | None = None, opacity: float = 1.0) -> SceneObject:
    """A box of edge lengths ``size`` at ``placement`` (4×4) or centred at ``centre``."""
    pose = placement if placement is not None else translation(centre)
    return SceneObject(name, "box", tuple(size), color, opacity, pose)


def torus(name: str, r_major: float, r_minor: float, color: Color = "#d62728", *, frame: str | None = None,
          placement: np.ndarray | None = None, opacity: float = 1.0) -> SceneObject:
    """A torus about the z axis of ``placement`` (relative to ``frame`` if given, e.g. a bat on a flange)."""
    return SceneObject(name, "torus", (r_major, r_minor), color, opacity, placement, frame)


def polyline(name: str, points: np.ndarray, color: Color = "#ff8c00", radius: float = 0.0, *,
             opacity: float = 1.0, visible: tuple[float, float] | None = None) -> SceneObject:
    """A path through ``points`` ``[K, 3]``: a tube of ``radius``, or a thin line for radius 0."""
    return SceneObject(name, "polyline", (radius,), color, opacity, points=points, visible=visible)


def arrow(name: str, start: Sequence[float], tip: Sequence[float], color: Color = "#2ca02c", radius: float = 0.006, *,
          opacity: float = 1.0, visible: tuple[float, float] | None = None) -> SceneObject:
    """An arrow from ``start`` to ``tip``: a shaft of ``radius`` and a cone three times as wide."""
    return SceneObject(name, "arrow", (radius,), color, opacity, points=np.array([start, tip], dtype=np.float64),
                       visible=visible)


@dataclass(frozen=True)
class Camera:
    """Where the view starts (world frame, m): the camera's position, the point it orbits, its vertical field of view."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    fov: float = 40.0


def translation(position: Sequence[float] | None) -> np.ndarray | None:
    """The 4×4 pose that moves by ``position`` (``None`` for ``None``)."""
    if position is None:
        return None
    m = np.eye(4)
    m[:3, 3] = np.asarray(position, dtype=np.float64).reshape(3)
    return m


def _rgb(color: Color) -> tuple[float, float, float]:
    """An RGB triple in [0, 1] from "#rrggbb" or a sequence of three floats."""
    if isinstance(color, str):
        if not re.fullmatch(r"#[0-9a-fA-F]{6}", color):
            raise ValueError(f"a colour must be '#rrggbb' or three numbers in [0, 1], got {color!r}")
        return tuple(int(color[i: i + 2], 16) / 255 for i in (1, 3, 5))  # type: ignore[return-value]
    rgb = tuple(float(c) for c in color)
    if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):
        raise ValueError(f"a colour must be '#rrggbb' or three numbers in [0, 1], got {color!r}")
    return rgb  # type: ignore[return-value]


def hex_color(color: Color) -> int:
    """The colour as meshcat's 0xRRGGBB integer."""
    r, g, b = (round(255 * c) for c in _rgb(color))
    return (r << 16) | (g << 8) | b


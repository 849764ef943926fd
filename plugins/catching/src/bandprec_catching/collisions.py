"""Collisions of the arm with itself and with its mount, on the URDF's collision meshes (Pinocchio + coal).

Pairs of links on the same or on adjacent joints touch already at rest (with all 27 pairs,
5 are in contact at q = [0, −1.57, 1.57, 0, 1.57, 0]) and are left out, as is the base link
with the mount it stands on. The mount is a
0.25 × 0.25 m column from the floor (1 m below the base) up to the base. One
``computeCollisions`` call costs milliseconds, so a check of many trajectories
subsamples the knots (``every``) and says so.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from bandprec.model.robots import example_robot_data_dir, ur10_urdf
from bandprec_catching.scene import SceneConfig, scene

__all__ = ["CollisionChecker"]

MOUNT_SIZE = (0.25, 0.25, 1.0)


class CollisionChecker:
    """Self- and mount-collision checks of joint trajectories in the catching scene."""

    def __init__(self, config: SceneConfig = SceneConfig()) -> None:
        import coal

        self.model = scene(config)
        self.geom = pin.buildGeomFromUrdf(
            self.model, str(ur10_urdf()), pin.COLLISION, package_dirs=[str(example_robot_data_dir())]
        )
        base = np.asarray(config.base_position, dtype=float)
        centre = base - np.array([0.0, 0.0, MOUNT_SIZE[2] / 2 + 1e-3])
        mount = pin.GeometryObject("mount", 0, pin.SE3(np.eye(3), centre), coal.Box(*MOUNT_SIZE))
        mount_id = self.geom.addGeometryObject(mount)
        objects = self.geom.geometryObjects
        for i in range(len(objects)):
            for j in range(i + 1, len(objects)):
                a, b = objects[i], objects[j]
                adjacent = abs(a.parentJoint - b.parentJoint) <= 1
                base_on_mount = {i, j} == {mount_id, self.geom.getGeometryId("base_link_0")}
                if not adjacent and not base_on_mount:
                    self.geom.addCollisionPair(pin.CollisionPair(i, j))
        self.data = self.model.createData()
        self.geom_data = pin.GeometryData(self.geom)

    @property
    def pairs(self) -> list[tuple[str, str]]:
        """The checked pairs of collision objects, by name."""
        names = [o.name for o in self.geom.geometryObjects]
        return [(names[p.first], names[p.second]) for p in self.geom.collisionPairs]

    def in_collision(self, q: np.ndarray) -> bool:
        """Whether the configuration ``q`` ``[D]`` collides."""
        return bool(pin.computeCollisions(self.model, self.data, self.geom, self.geom_data, np.asarray(q, float), True))

    def colliding_pairs(self, q: np.ndarray) -> list[tuple[str, str]]:
        """The checked pairs that collide in configuration ``q`` ``[D]``."""
        pin.computeCollisions(self.model, self.data, self.geom, self.geom_data, np.asarray(q, float), False)
        pairs = self.pairs
        return [pairs[k] for k, r in enumerate(self.geom_data.collisionResults) if r.isCollision()]

    def check(self, q: np.ndarray, every: int = 1) -> np.ndarray:
        """Per trajectory of ``q`` ``[N, T, D]``: does any checked knot (every ``every``-th, and the last) collide?"""
        return self.first_collisions(q, every) >= 0

    def first_collisions(self, q: np.ndarray, every: int = 1) -> np.ndarray:
        """Per trajectory, the first checked knot that collides (-1: none)."""
        q = np.asarray(q, dtype=float)
        knots = sorted(set(range(0, q.shape[1], every)) | {q.shape[1] - 1})
        first = np.full(len(q), -1)
        for i, traj in enumerate(q):
            first[i] = next((k for k in knots if self.in_collision(traj[k])), -1)
        return first

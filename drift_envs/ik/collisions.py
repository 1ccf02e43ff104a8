"""The geom pairs the IK keeps apart, for any backend: the two arms, the arms and the floor,
and the arms and a task's static obstacles (world geoms in :data:`drift_envs.scene.OBSTACLE_GROUP`).

Pairs follow MuJoCo's own rules for which geoms can collide: geoms of one body (or of bodies
welded together), of a body and its parent, and pairs whose contype / conaffinity bits do not
match are left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

from drift_envs import scene


@dataclass(frozen=True)
class CollisionGroup:
    """Geom pairs (each of ``geoms_a`` with each of ``geoms_b``) the IK keeps apart.

    Attributes:
        geoms_a, geoms_b: MuJoCo geom ids (colliding geoms only).
        minimum_distance: the gap (m) each pair keeps.
        detection_distance: pairs farther apart than this (m) are not constrained.
    """

    geoms_a: tuple[int, ...]
    geoms_b: tuple[int, ...]
    minimum_distance: float
    detection_distance: float


def subtree_geoms(model: mujoco.MjModel, body: str) -> tuple[int, ...]:
    """The colliding geoms of ``body`` and every body below it, in id order."""
    root = model.body(body).id
    inside = {root}
    for b in range(root + 1, model.nbody):  # a child's id is always larger than its parent's
        if int(model.body_parentid[b]) in inside:
            inside.add(b)
    return tuple(
        g
        for g in range(model.ngeom)
        if int(model.geom_bodyid[g]) in inside
        and (model.geom_contype[g] or model.geom_conaffinity[g])
    )


def collision_groups(model: mujoco.MjModel) -> tuple[CollisionGroup, CollisionGroup]:
    """The two arms against each other (0.03 m apart, from link2 out), and each arm from
    link4 out against the floor (0.002 m)."""
    low = subtree_geoms(model, scene.GRIPPER_ARM + "link4") + subtree_geoms(
        model, scene.CAMERA_ARM + "link4"
    )
    return (
        CollisionGroup(
            subtree_geoms(model, scene.GRIPPER_ARM + "link2"),
            subtree_geoms(model, scene.CAMERA_ARM + "link2"),
            minimum_distance=0.03,
            detection_distance=0.1,
        ),
        CollisionGroup(
            low, (model.geom(scene.FLOOR_GEOM).id,), minimum_distance=0.002, detection_distance=0.05
        ),
    )


def obstacle_geoms(model: mujoco.MjModel) -> tuple[int, ...]:
    """The colliding geoms fixed to the world in geom group
    :data:`drift_envs.scene.OBSTACLE_GROUP` (walls, shelves: what a task puts in the way)."""
    return tuple(
        g
        for g in range(model.ngeom)
        if int(model.geom_group[g]) == scene.OBSTACLE_GROUP
        and int(model.body_weldid[model.geom_bodyid[g]]) == 0
        and (model.geom_contype[g] or model.geom_conaffinity[g])
    )


def obstacle_groups(model: mujoco.MjModel) -> tuple[CollisionGroup, ...]:
    """Each arm from link4 out against the scene's obstacles (:func:`obstacle_geoms`), kept
    as far apart as the two arms (0.03 m, one margin for placo); empty without obstacles."""
    obstacles = obstacle_geoms(model)
    if not obstacles:
        return ()
    arms, _ = collision_groups(model)
    low = subtree_geoms(model, scene.GRIPPER_ARM + "link4") + subtree_geoms(
        model, scene.CAMERA_ARM + "link4"
    )
    return (
        CollisionGroup(
            low,
            obstacles,
            minimum_distance=arms.minimum_distance,
            detection_distance=arms.detection_distance,
        ),
    )


def _can_collide(model: mujoco.MjModel, a: int, b: int) -> bool:
    weld_a = int(model.body_weldid[model.geom_bodyid[a]])
    weld_b = int(model.body_weldid[model.geom_bodyid[b]])
    if weld_a == weld_b:
        return False
    parent_a = int(model.body_weldid[model.body_parentid[weld_a]])
    parent_b = int(model.body_weldid[model.body_parentid[weld_b]])
    if weld_a == parent_b or weld_b == parent_a:
        return False
    return bool(
        (model.geom_contype[a] & model.geom_conaffinity[b])
        or (model.geom_contype[b] & model.geom_conaffinity[a])
    )


def group_pairs(model: mujoco.MjModel, group: CollisionGroup) -> list[tuple[int, int]]:
    """The group's geom pairs that can collide: ``(a, b)`` with ``a`` from ``geoms_a`` and
    ``b`` from ``geoms_b``, in the groups' order, each unordered pair once."""
    pairs, seen = [], set()
    for a in group.geoms_a:
        for b in group.geoms_b:
            key = (min(a, b), max(a, b))
            if key not in seen and _can_collide(model, a, b):
                seen.add(key)
                pairs.append((a, b))
    return pairs

"""The robot for pinocchio (and so placo), written from the compiled MuJoCo model.

placo loads a robot through pinocchio's MJCF parser, which reads a subset of MJCF: no
``<frame>`` elements (``MjSpec.attach`` writes them), no keyframes (placo rejects them), no
planes, and with a free-flyer root joint only the first body under ``<worldbody>``. So rather
than saving our spec, :func:`pinocchio_mjcf` writes a plain MJCF document from the *compiled*
``MjModel``: every body with its compiled pose relative to its parent, every hinge and slide
joint with its axis and range, the inertias, the colliding primitive geoms, and the sites
(which pinocchio turns into frames). Everything hangs below one root body, :data:`ROOT_BODY`,
that placo's free-flyer carries and its solver keeps fixed at the world origin. Nothing of the
kinematics is written by hand: it is MuJoCo's own compiled description, so the two agree to
rounding (``tests/envs/test_placo_ik.py``).

World planes (the floor) are left out of the document; :func:`plane_geoms` lists them for the
backend to add as half-spaces. Other world geoms (a task's walls) hang on the root body, which
stays at the world origin.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from drift_envs.errors import InvalidArgumentError

ROOT_BODY = "robot_root"

_JOINT_TYPES = {
    int(mujoco.mjtJoint.mjJNT_HINGE): "hinge",
    int(mujoco.mjtJoint.mjJNT_SLIDE): "slide",
}
# MJCF geom type and how many of MuJoCo's three size numbers it uses.
_GEOM_TYPES = {
    int(mujoco.mjtGeom.mjGEOM_SPHERE): ("sphere", 1),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): ("capsule", 2),
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): ("ellipsoid", 3),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): ("cylinder", 2),
    int(mujoco.mjtGeom.mjGEOM_BOX): ("box", 3),
}


def _numbers(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(values))


def is_colliding(model: mujoco.MjModel, geom: int) -> bool:
    """Whether MuJoCo collides the geom at all (pinocchio reads the others as visual)."""
    return bool(model.geom_contype[geom] or model.geom_conaffinity[geom])


def plane_geoms(model: mujoco.MjModel) -> list[int]:
    """The colliding planes (the floor): pinocchio's MJCF parser has no planes."""
    return [
        g
        for g in range(model.ngeom)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE and is_colliding(model, g)
    ]


def pinocchio_geometry_names(model: mujoco.MjModel) -> dict[int, str]:
    """MuJoCo geom id -> name of the collision object pinocchio makes of it.

    pinocchio names the k-th geom of a body ``"<body>_<k>"`` (it ignores geom names); the
    document holds exactly the colliding primitive geoms, in MuJoCo's order.
    """
    names: dict[int, str] = {}
    count: dict[int, int] = {}
    for g in range(model.ngeom):
        if int(model.geom_type[g]) in _GEOM_TYPES and is_colliding(model, g):
            body = int(model.geom_bodyid[g])  # world geoms (a task's walls) go on the root
            k = count.get(body, 0)
            count[body] = k + 1
            names[g] = f"{ROOT_BODY if body == 0 else model.body(body).name}_{k}"
    return names


def _add_bodies(model: mujoco.MjModel, worldbody: ET.Element) -> dict[int, ET.Element]:
    """Every body under the root body, with its compiled pose and inertia; by body id."""
    bodies = {0: ET.SubElement(worldbody, "body", name=ROOT_BODY)}
    for b in range(1, model.nbody):
        element = ET.SubElement(
            bodies[int(model.body_parentid[b])],
            "body",
            name=model.body(b).name,
            pos=_numbers(model.body_pos[b]),
            quat=_numbers(model.body_quat[b]),
        )
        if model.body_mass[b] > 0:
            ET.SubElement(
                element,
                "inertial",
                pos=_numbers(model.body_ipos[b]),
                quat=_numbers(model.body_iquat[b]),
                mass=repr(float(model.body_mass[b])),
                diaginertia=_numbers(model.body_inertia[b]),
            )
        bodies[b] = element
    return bodies


def _add_joints(model: mujoco.MjModel, bodies: dict[int, ET.Element]) -> None:
    """Every (hinge or slide) joint in its body, before the body's children."""
    for j in range(model.njnt):
        kind = _JOINT_TYPES.get(int(model.jnt_type[j]))
        name = model.joint(j).name
        if kind is None:
            raise InvalidArgumentError(
                f"joint {name!r}: only hinge and slide joints can be exported for pinocchio"
            )
        if model.qpos0[model.jnt_qposadr[j]] != 0.0:
            raise InvalidArgumentError(f"joint {name!r}: a non-zero ref cannot be exported")
        attributes = {
            "name": name,
            "type": kind,
            "pos": _numbers(model.jnt_pos[j]),
            "axis": _numbers(model.jnt_axis[j]),
        }
        if model.jnt_limited[j]:
            attributes |= {"limited": "true", "range": _numbers(model.jnt_range[j])}
        # A body's joints come before its children, in MuJoCo's order.
        body = bodies[int(model.jnt_bodyid[j])]
        position = sum(1 for child in body if child.tag in ("inertial", "joint"))
        body.insert(position, ET.Element("joint", attributes))


def _add_geoms_and_sites(model: mujoco.MjModel, bodies: dict[int, ET.Element]) -> None:
    """The colliding primitive geoms and every site (pinocchio's frames)."""
    for g in pinocchio_geometry_names(model):
        kind, n_size = _GEOM_TYPES[int(model.geom_type[g])]
        ET.SubElement(
            bodies[int(model.geom_bodyid[g])],
            "geom",
            type=kind,
            size=_numbers(model.geom_size[g][:n_size]),
            pos=_numbers(model.geom_pos[g]),
            quat=_numbers(model.geom_quat[g]),
            contype="1",
            conaffinity="1",
        )
    for s in range(model.nsite):
        ET.SubElement(
            bodies[int(model.site_bodyid[s])],
            "site",
            name=model.site(s).name,
            pos=_numbers(model.site_pos[s]),
            quat=_numbers(model.site_quat[s]),
        )


def pinocchio_mjcf(model: mujoco.MjModel) -> str:
    """A self-contained MJCF document of ``model``'s bodies, joints, geoms and sites."""
    if not isinstance(model, mujoco.MjModel):
        raise InvalidArgumentError(f"model must be a mujoco.MjModel, got {type(model).__name__}")
    root = ET.Element("mujoco", model="drift_robot")
    ET.SubElement(root, "compiler", angle="radian", autolimits="false")
    bodies = _add_bodies(model, ET.SubElement(root, "worldbody"))
    _add_joints(model, bodies)
    _add_geoms_and_sites(model, bodies)
    return ET.tostring(root, encoding="unicode")

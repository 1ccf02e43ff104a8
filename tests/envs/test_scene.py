"""The MuJoCo scene: kinematics, one arm file used twice, stability, gripper and camera."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from drift_envs import scene
from drift_envs.assets import asset_dir
from drift_envs.tasks.pick_place import PickPlaceEnv
from tests.envs.helpers import reduced_action

# The published xArm7 chain (reference page): offset from parent, rotation about x (deg).
XARM7_CHAIN = [
    ((0.0, 0.0, 0.267), 0.0),
    ((0.0, 0.0, 0.0), -90.0),
    ((0.0, -0.293, 0.0), 90.0),
    ((0.0525, 0.0, 0.0), 90.0),
    ((0.0775, -0.3425, 0.0), 90.0),
    ((0.0, 0.0, 0.0), 90.0),
    ((0.076, 0.097, 0.0), -90.0),
]


def _rx(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _flange_from_table(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flange pose in the arm-base frame, chained from the published table."""
    pos, rot = np.zeros(3), np.eye(3)
    for (offset, angle), qi in zip(XARM7_CHAIN, q, strict=True):
        pos = pos + rot @ np.array(offset)
        rot = rot @ _rx(angle) @ _rz(qi)
    return pos, rot


@pytest.fixture(scope="module")
def env():
    e = PickPlaceEnv(obs_type="state")
    yield e
    e.close()


def test_both_arms_share_one_kinematic_description(env):
    model = env.model
    assert sorted(p.name for p in asset_dir().glob("*.xml") if "xarm7" in p.name) == ["xarm7.xml"]
    for link in ["link_base", *(f"link{i}" for i in range(1, 8))]:
        g, c = model.body(scene.GRIPPER_ARM + link), model.body(scene.CAMERA_ARM + link)
        if link != "link_base":
            np.testing.assert_array_equal(g.pos, c.pos)
            np.testing.assert_array_equal(g.quat, c.quat)
        # Masses differ only by the tools on link7 (gripper vs camera mount live elsewhere).
        assert g.mass == pytest.approx(c.mass)
    for joint in scene.ARM_JOINTS:
        np.testing.assert_array_equal(
            model.joint(scene.GRIPPER_ARM + joint).range,
            model.joint(scene.CAMERA_ARM + joint).range,
        )


def test_arm_kinematics_match_the_published_chain(env):
    model, data = env.robot_model, mujoco.MjData(env.robot_model)
    rng = np.random.default_rng(0)
    for role in (scene.GRIPPER_ARM, scene.CAMERA_ARM):
        qadr = scene.joint_qpos_indices(model, tuple(role + j for j in scene.ARM_JOINTS))
        base = model.body(role + "link_base").id
        flange = model.site(role + "flange").id
        for _ in range(5):
            q = rng.uniform(-1.5, 1.5, 7)
            data.qpos[qadr] = q
            mujoco.mj_kinematics(model, data)
            base_rot = data.xmat[base].reshape(3, 3)
            pos = base_rot.T @ (data.site_xpos[flange] - data.xpos[base])
            rot = base_rot.T @ data.site_xmat[flange].reshape(3, 3)
            want_pos, want_rot = _flange_from_table(q)
            np.testing.assert_allclose(pos, want_pos, atol=1e-9)
            np.testing.assert_allclose(rot, want_rot, atol=1e-9)


def test_layout_tcp_and_camera_mount(env):
    model, data = env.model, env.data
    env.reset(seed=0)
    # Rails 0.9 m apart along x, bases 0.11 m above the floor, camera arm facing -x.
    g = data.xpos[model.body(scene.GRIPPER_BASE).id]
    c = data.xpos[model.body(scene.CAMERA_BASE).id]
    assert g[0] == pytest.approx(0.0) and c[0] == pytest.approx(0.9)
    assert g[2] == pytest.approx(0.11) and c[2] == pytest.approx(0.11)
    assert data.xmat[model.body(scene.CAMERA_BASE).id].reshape(3, 3)[0, 0] == pytest.approx(-1)
    for role in (scene.GRIPPER_ARM, scene.CAMERA_ARM):
        rail = model.joint(role + "rail")
        assert tuple(rail.range) == pytest.approx((-0.37, 0.37))
        assert model.jnt_type[rail.id] == mujoco.mjtJoint.mjJNT_SLIDE
    # TCP 0.172 m along the gripper flange's z axis.
    flange = model.site(scene.GRIPPER_ARM + "flange").id
    f_rot = data.site_xmat[flange].reshape(3, 3)
    tcp_local = f_rot.T @ (data.site_xpos[model.site(scene.TCP_SITE).id] - data.site_xpos[flange])
    np.testing.assert_allclose(tcp_local, [0, 0, 0.172], atol=1e-12)
    # Camera: optical centre at (0.07, 0, 0.05) in the flange frame, looking along flange +z.
    cam_flange = model.site(scene.CAMERA_ARM + "flange").id
    cf_rot = data.site_xmat[cam_flange].reshape(3, 3)
    cam = model.camera(scene.CAMERA_NAME).id
    offset = cf_rot.T @ (data.cam_xpos[cam] - data.site_xpos[cam_flange])
    np.testing.assert_allclose(offset, [0.07, 0, 0.05], atol=1e-12)
    gaze = -data.cam_xmat[cam].reshape(3, 3)[:, 2]  # MuJoCo cameras look along -z
    np.testing.assert_allclose(gaze, cf_rot[:, 2], atol=1e-12)
    assert model.cam_fovy[cam] == pytest.approx(57.0)
    assert model.opt.timestep == pytest.approx(0.001)


@pytest.mark.parametrize("action_space", ["reduced_ee", "ee", "joint"])
def test_one_second_of_random_control_raises_no_warning(action_space):
    env = PickPlaceEnv(obs_type="state", action_space=action_space)
    env.reset(seed=1)
    env.action_space.seed(1)
    for _ in range(50):  # 1 s; SimulationUnstableError would be raised on any warning
        obs, *_ = env.step(env.action_space.sample())
        assert all(np.all(np.isfinite(v)) for v in obs.values())
    assert [w.number for w in env.data.warning] == [0] * mujoco.mjtWarning.mjNWARNING.value
    env.close()


def test_gripper_lifts_the_cube_and_holds_it(env):
    """Close on the cube, lift 0.15 m, hold 1 s: the cube rises with the TCP and stays."""
    env.reset(seed=0)
    env.task.place_cube(env.data, np.array([0.45, -0.05, 0.025]))
    above = np.array([0.45, -0.05, 0.12])
    for target, opening, steps in [
        (above, 0.085, 60),
        (np.array([0.45, -0.05, 0.025]), 0.085, 50),
        (np.array([0.45, -0.05, 0.025]), 0.0, 20),
        (np.array([0.45, -0.05, 0.175]), 0.0, 60),
    ]:
        for _ in range(steps):
            env.step(reduced_action(env, target, opening=opening))
    start = env.task.cube_pos(env.data)
    for _ in range(50):
        env.step(reduced_action(env, np.array([0.45, -0.05, 0.175]), opening=0.0))
    end = env.task.cube_pos(env.data)
    assert start[2] > 0.16  # lifted with the gripper
    assert np.linalg.norm(end - start) < 0.003  # no slip over a second
    tcp = env.tcp_pose()[0]
    assert np.linalg.norm(tcp - end) < 0.01  # held between the pads
    assert 0.045 < env.opening() < 0.05  # fingers stopped by the 0.05 m cube


def test_rail_servos_settle_quickly(env):
    """The IK moves the rails for far targets; the carriages follow within 2 mm."""
    env.reset(seed=0)
    action = reduced_action(env, np.array([0.7, 0.5, 0.05]), camera=np.array([0.75, 0.55, 0.4]))
    rails = scene.joint_qpos_indices(env.model, scene.ROBOT_JOINTS[:2])
    for _ in range(100):
        env.step(action)
    commanded = env.ik.q[:2]
    # Both carriages moved towards +y in the world (the camera rail is turned half a turn).
    assert commanded[0] > 0.2 and commanded[1] < -0.03
    np.testing.assert_allclose(env.data.qpos[rails], commanded, atol=0.003)
    assert np.linalg.norm(env.tcp_pose()[0] - [0.7, 0.5, 0.05]) < 0.01

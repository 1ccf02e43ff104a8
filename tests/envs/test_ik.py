"""The camera-pointing IK: its custom task, tracking, pointing, limits and collisions."""

from __future__ import annotations

import mink
import mujoco
import numpy as np
import pytest

from drift_envs import scene
from drift_envs.errors import InvalidArgumentError
from drift_envs.ik import IKTargets, make_ik_backend
from drift_envs.ik.image_roll import image_roll
from drift_envs.ik.mink_level_task import LevelTask
from drift_envs.rotations import (
    CAMERA_FORWARD,
    GRIPPER_DOWN,
    euler_to_matrix,
    from_relative_euler,
    rotation_from_vector,
)
from drift_envs.tasks.base import READY_POSTURE
from drift_envs.tasks.pick_place import PickPlaceEnv
from tests.envs.helpers import IK_BACKENDS, make_env, reachable_targets, reduced_action


def _rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _random_robot_q(model: mujoco.MjModel, rng: np.random.Generator) -> np.ndarray:
    ranges = scene.joint_ranges(model, scene.ROBOT_JOINTS)
    return rng.uniform(ranges[:, 0], ranges[:, 1]) * 0.6 + 0.4 * READY_POSTURE


@pytest.fixture(scope="module")
def robot_model() -> mujoco.MjModel:
    spec = scene.build_spec("pick_place.xml")
    return scene.robot_spec(spec, ("cube", "target")).compile()


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    return rotation_from_vector(rng.normal(size=3) * 2.0)


def test_image_roll_gradient_matches_finite_differences():
    """The one image-roll formula of both backends: d roll / dt = g . omega for a world-frame
    angular velocity omega, checked by turning the frame about each world axis."""
    rng = np.random.default_rng(0)
    eps = 1e-6
    checked = 0
    for _ in range(50):
        rot = _random_rotation(rng)
        result = image_roll(rot)
        if result is None:
            continue
        roll, gradient = result
        assert roll == pytest.approx(np.arctan2(rot[2, 0], rot[2, 1]), abs=1e-12)
        numeric = np.zeros(3)
        for axis in range(3):
            turn = np.zeros(3)
            turn[axis] = eps
            plus = image_roll(rotation_from_vector(turn) @ rot)
            minus = image_roll(rotation_from_vector(-turn) @ rot)
            assert plus is not None and minus is not None
            numeric[axis] = (plus[0] - minus[0]) / (2 * eps)
        np.testing.assert_allclose(gradient, numeric, atol=1e-6)
        # Only turning about the gaze axis changes the roll.
        gaze = -rot[:, 2]
        horizontal = np.cross(gaze, [0.0, 0.0, 1.0])
        assert abs(gradient @ horizontal) < 1e-9
        checked += 1
    assert checked > 40


def test_image_roll_is_undefined_looking_straight_down_and_zero_when_level():
    down = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # -z along world -z
    assert image_roll(down) is None
    level = CAMERA_FORWARD  # looking along world -x, image x horizontal, image y up
    roll, _ = image_roll(level)
    assert roll == 0.0
    upside_down = level @ np.diag([-1.0, -1.0, 1.0])
    assert abs(image_roll(upside_down)[0]) == pytest.approx(np.pi)


def test_mink_level_task_is_the_image_roll_through_the_site_jacobian(robot_model):
    config = mink.Configuration(robot_model)
    task = LevelTask(scene.CAMERA_SITE)
    cam = robot_model.site(scene.CAMERA_SITE).id
    q_idx = scene.joint_qpos_indices(robot_model, scene.ROBOT_JOINTS)
    rng = np.random.default_rng(1)
    jac_rot = np.zeros((3, robot_model.nv))
    for _ in range(5):
        q = config.q
        q[q_idx] = _random_robot_q(robot_model, rng)
        config.update(q)
        roll, gradient = image_roll(config.data.site_xmat[cam].reshape(3, 3))
        mujoco.mj_jacSite(robot_model, config.data, None, jac_rot, cam)
        assert task.compute_error(config)[0] == pytest.approx(roll, abs=1e-12)
        np.testing.assert_allclose(task.compute_jacobian(config)[0], gradient @ jac_rot)
        assert np.abs(gradient @ jac_rot).max() > 1e-3  # the camera arm's joints move the roll
        weighted_jacobian, weighted_error, _ = task.compute_qp_residual(config)
        np.testing.assert_allclose(weighted_error, -task.cost * task.gain * roll)
        np.testing.assert_allclose(weighted_jacobian, task.cost[:, None] * (gradient @ jac_rot))


def test_unknown_backend_and_bad_arguments_are_rejected(robot_model):
    with pytest.raises(InvalidArgumentError, match="ik_backend"):
        make_ik_backend("nonexistent", robot_model, posture=READY_POSTURE)
    with pytest.raises(InvalidArgumentError, match="look_at_offset"):
        make_ik_backend("mink", robot_model, posture=READY_POSTURE, look_at_offset=(0, 0))
    with pytest.raises(InvalidArgumentError, match="posture"):
        make_ik_backend("mink", robot_model, posture=np.zeros(3))


def test_reachable_targets_are_reached_within_5mm_and_2deg(backend_env):
    """Physical TCP (after the servos settle) against random reachable pose targets."""
    env = backend_env
    env.reset(seed=0)
    rng = np.random.default_rng(2)
    for _ in range(6):
        tcp, euler, camera = reachable_targets(rng)
        action = reduced_action(env, tcp, euler, camera)
        for _ in range(60):
            env.step(action)
        pos, rot = env.tcp_pose()
        target_rot = from_relative_euler(euler, GRIPPER_DOWN)
        assert np.linalg.norm(pos - tcp) < 0.005
        assert _rotation_error_deg(rot, target_rot) < 2.0
        assert np.linalg.norm(env.camera_pose()[0] - camera) < 0.005


def _pixel_error(env: PickPlaceEnv, point: np.ndarray) -> float:
    """Distance (pixels) of ``point``'s projection from the centre of the viewpoint image."""
    cam = env.model.camera(scene.CAMERA_NAME).id
    pos = env.data.cam_xpos[cam]
    rot = env.data.cam_xmat[cam].reshape(3, 3)
    local = rot.T @ (point - pos)
    assert local[2] < 0  # in front of the camera
    focal = 0.5 * env.height / np.tan(np.radians(env.model.cam_fovy[cam]) / 2)
    return float(focal * np.hypot(local[0], local[1]) / -local[2])


@pytest.mark.parametrize("backend", IK_BACKENDS)
@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.0, 0.0, -0.08)])
def test_look_at_point_stays_at_the_image_centre_while_the_gripper_moves(offset, backend):
    env = make_env(backend, look_at_offset=offset)  # 96 x 96 image
    env.reset(seed=0)
    errors, level = [], []
    centre = np.array([0.45, 0.0, 0.2])
    for t in range(-40, 150):  # 40 steps to get to the start of the loop, then measure
        phase = 2 * np.pi * max(t, 0) / 150  # a 0.8 m loop in 3 s: up to 0.32 m/s
        tcp = centre + np.array(
            [0.1 * np.cos(phase), 0.15 * np.sin(phase), 0.05 * np.sin(2 * phase)]
        )
        camera = np.array([0.75, -0.3 + 0.1 * np.sin(phase / 2), 0.5])
        env.step(reduced_action(env, tcp, (0.0, 0.0, 0.3 * np.sin(phase)), camera))
        if t >= 0:
            tcp_pos, tcp_rot = env.tcp_pose()
            errors.append(_pixel_error(env, tcp_pos + tcp_rot @ np.asarray(offset)))
            cam_rot = env.data.cam_xmat[env.model.camera(scene.CAMERA_NAME).id].reshape(3, 3)
            level.append((cam_rot[2, 0], cam_rot[2, 1]))
    level = np.array(level)
    assert max(errors) < 3.0, f"look-at point up to {max(errors):.2f} px off centre"
    assert np.degrees(np.abs(np.arcsin(level[:, 0]))).max() < 1.0  # image x stays horizontal
    assert np.all(level[:, 1] > 0)  # and the image is upright
    env.close()


@pytest.mark.parametrize("backend", IK_BACKENDS)
def test_ee_space_reaches_a_given_camera_orientation(backend):
    env = make_env(backend, action_space="ee")
    env.reset(seed=0)
    physical = env.agent_pos_physical()
    cam_euler = np.array([0.0, 0.5, 0.4])  # pitched down, turned
    action = np.concatenate([physical[:9], cam_euler, physical[9:]])
    for _ in range(60):
        env.step(env.action_layout.to_normalised(action).astype(np.float32))
    _, cam_rot = env.camera_pose()
    assert _rotation_error_deg(cam_rot, euler_to_matrix(cam_euler) @ CAMERA_FORWARD) < 2.0
    env.close()


def _reachable_distances(env: PickPlaceEnv, target: np.ndarray, n: int) -> float:
    """Smallest TCP-to-target distance over random configurations of the gripper arm."""
    model, data = env.robot_model, mujoco.MjData(env.robot_model)
    q_idx = scene.joint_qpos_indices(model, scene.ROBOT_JOINTS)
    ranges = scene.joint_ranges(model, scene.ROBOT_JOINTS)
    tcp = model.site(scene.TCP_SITE).id
    rng = np.random.default_rng(3)
    best = np.inf
    for _ in range(n):
        data.qpos[q_idx] = rng.uniform(ranges[:, 0], ranges[:, 1])
        mujoco.mj_kinematics(model, data)
        best = min(best, float(np.linalg.norm(data.site_xpos[tcp] - target)))
    return best


def _solution_data(env: PickPlaceEnv, opening: float) -> mujoco.MjData:
    """The robot model posed at the IK's current solution (any backend), fingers at
    ``opening``."""
    model = env.robot_model
    data = mujoco.MjData(model)
    data.qpos[scene.joint_qpos_indices(model, scene.ROBOT_JOINTS)] = env.ik.q
    data.qpos[scene.joint_qpos_indices(model, scene.FINGER_JOINTS)] = 0.5 * opening
    mujoco.mj_kinematics(model, data)
    return data


def test_unreachable_target_gives_the_closest_reachable_pose(backend_env):
    env = backend_env
    env.reset(seed=0)
    ik = env.ik
    target = np.array([-0.6, -1.2, 0.2])  # far outside reach, away from the camera arm
    targets = IKTargets(target, GRIPPER_DOWN, np.array([0.75, -0.3, 0.5]), opening=0.085)
    distances = []
    tcp = env.robot_model.site(scene.TCP_SITE).id
    for _ in range(150):
        q = ik.solve(targets)
        assert np.all(np.isfinite(q))
        distances.append(np.linalg.norm(_solution_data(env, 0.085).site_xpos[tcp] - target))
    ranges = scene.joint_ranges(env.robot_model, scene.ROBOT_JOINTS)
    assert np.all(q >= ranges[:, 0] - 1e-3) and np.all(q <= ranges[:, 1] + 1e-3)
    assert distances[-1] < distances[0] - 0.5
    assert abs(distances[-1] - distances[-2]) < 1e-4  # settled, not oscillating
    # No random configuration of the arm comes closer (up to a centimetre).
    assert distances[-1] <= _reachable_distances(env, target, 20000) + 0.01


def test_random_extreme_targets_never_give_nan_or_exceptions(backend_env):
    env = backend_env
    env.reset(seed=0)
    rng = np.random.default_rng(4)
    for _ in range(50):
        action = rng.choice([-1.0, 1.0], size=10).astype(np.float32)
        env.step(action)
        assert np.all(np.isfinite(env.ik.q))
    assert env.ik.failures == 0


def _min_distance(model, data, geoms_a, geoms_b) -> float:
    fromto = np.zeros(6)
    return min(
        mujoco.mj_geomDistance(model, data, a, b, 1.0, fromto) for a in geoms_a for b in geoms_b
    )


def _arm_geoms(model, role: str) -> list[int]:
    ids = mink.get_subtree_geom_ids(model, model.body(role + "link2").id)
    return [g for g in ids if model.geom_contype[g]]


def _arm_gap(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    return _min_distance(
        model, data, _arm_geoms(model, scene.GRIPPER_ARM), _arm_geoms(model, scene.CAMERA_ARM)
    )


def test_arms_keep_apart_when_the_gripper_is_sent_into_the_camera(backend_env):
    """The IK keeps 0.03 m between the arms, up to the creep of its linearised distances
    (about 2 mm here: the camera swings fast to look at a point centimetres away); the
    servos follow it within a few millimetres."""
    env = backend_env
    env.reset(seed=0)
    camera = np.array([0.7, -0.1, 0.35])
    for _ in range(60):
        env.step(reduced_action(env, np.array([0.45, 0.0, 0.3]), camera=camera))
    solution_gaps = []
    for _ in range(80):  # now aim the TCP at the camera itself
        env.step(reduced_action(env, camera, camera=camera))
        solution_gaps.append(_arm_gap(env.robot_model, _solution_data(env, 0.085)))
    assert min(solution_gaps) > 0.025
    assert _arm_gap(env.model, env.data) > 0.02
    assert np.linalg.norm(env.tcp_pose()[0] - camera) < 0.1  # the arms did meet


def test_gripper_stops_at_the_floor(backend_env):
    env = backend_env
    env.reset(seed=0)
    env.task.place_cube(env.data, np.array([0.2, 0.4, 0.025]))  # out of the way
    for _ in range(80):
        env.step(reduced_action(env, np.array([0.45, -0.2, -0.05]), opening=0.0))
    for model, data in ((env.model, env.data), (env.robot_model, _solution_data(env, 0.0))):
        pads = [model.geom(n).id for n in scene.PAD_GEOMS]
        floor = [model.geom(scene.FLOOR_GEOM).id]
        # Physics and the IK's own solution: the pads stop at the floor, not 7 cm below it.
        assert _min_distance(model, data, pads, floor) > -0.001
    assert env.tcp_pose()[0][2] > 0.018  # the pads reach 0.02 below the TCP


@pytest.mark.parametrize("backend", IK_BACKENDS)
def test_a_tilted_grasp_at_the_floor_keeps_the_fingers_above_it(robot_model, backend):
    """The fingers are set from the opening, not solved for: the floor limit must be met by
    the arm with the fingers where the opening puts them (16-20 mm into the floor when the
    QP could move them instead)."""
    if backend == "placo":
        pytest.importorskip("placo")
    ik = make_ik_backend(backend, robot_model, posture=READY_POSTURE)
    data = mujoco.MjData(robot_model)
    fingers = [robot_model.geom(scene.GRIPPER_ARM + n).id for n in ("left_pad", "right_pad")]
    fingers += [robot_model.geom(scene.GRIPPER_ARM + n).id for n in ("left_link", "right_link")]
    floor = [robot_model.geom(scene.FLOOR_GEOM).id]
    for tilt in ([0.3, -0.35, 0.5], [-0.4, 0.3, 0.0]):
        rot = from_relative_euler(np.array(tilt), GRIPPER_DOWN)
        targets = IKTargets(
            np.array([0.5, 0.1, 0.02]), rot, np.array([0.8, -0.2, 0.5]), opening=0.085
        )
        data.qpos[scene.joint_qpos_indices(robot_model, scene.ROBOT_JOINTS)] = ik.settle(targets)
        data.qpos[scene.joint_qpos_indices(robot_model, scene.FINGER_JOINTS)] = 0.0425
        mujoco.mj_kinematics(robot_model, data)
        assert _min_distance(robot_model, data, fingers, floor) > 0.0015  # the IK keeps 0.002


def test_the_tcp_tracks_a_target_moving_at_a_quarter_metre_per_second(backend_env):
    """The servos follow the IK's moving solution: the velocity feed-forward cancels the lag
    of a position servo, (kv / kp) * speed = 0.1 s * 0.25 m/s = 25 mm without it (measured:
    about 1.3 mm with it, 23 mm without)."""
    env = backend_env
    env.reset(seed=0)
    start, end = np.array([0.35, -0.15, 0.20]), np.array([0.55, 0.15, 0.20])
    for _ in range(40):
        env.step(reduced_action(env, start))
    steps = 72  # 0.36 m in 1.44 s: 0.25 m/s, the experts' speed
    lags = []
    for t in range(steps + 1):
        target = start + (end - start) * t / steps
        env.step(reduced_action(env, target))
        lags.append(np.linalg.norm(env.tcp_pose()[0] - target))
    lags = np.array(lags[10:])  # once the motion is under way
    assert lags.max() < 0.004, f"the TCP lags {1e3 * lags.max():.1f} mm behind a moving target"


def test_mink_modules_use_only_minks_public_names():
    """Our mink code imports only names mink exports at its top level (no private names, no
    submodules), so a mink release that moves its internals cannot break it silently."""
    import ast
    from pathlib import Path

    import drift_envs.ik

    folder = Path(drift_envs.ik.__file__).parent
    used = set()
    for path in sorted(folder.glob("mink_*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("mink"):
                assert node.module == "mink", f"{path.name} imports from {node.module}"
                used.update(alias.name for alias in node.names)
            elif isinstance(node, ast.Attribute) and getattr(node.value, "id", None) == "mink":
                used.add(node.attr)
    assert used, "no mink names found: the scan is broken"
    private = sorted(name for name in used if name.startswith("_"))
    missing = sorted(name for name in used if not hasattr(mink, name))
    assert not private and not missing, f"private: {private}, not exported by mink: {missing}"

"""The placo IK backend: its robot model against MuJoCo's, and its behaviour against mink's."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import textwrap
from pathlib import Path

import mujoco
import numpy as np
import pytest

from drift_envs import scene
from drift_envs.ik import IKTargets, make_ik_backend
from drift_envs.ik.collisions import collision_groups, group_pairs
from drift_envs.ik.image_roll import image_roll
from drift_envs.ik.pinocchio_mjcf import pinocchio_geometry_names
from drift_envs.rotations import GRIPPER_DOWN, from_relative_euler
from drift_envs.tasks.base import READY_POSTURE
from drift_envs.tasks.pick_place import PickPlaceTask
from tests.envs.helpers import make_env, reachable_targets, reduced_action

pytest.importorskip("placo")

FINGERS = 0.03  # m per finger, an arbitrary opening for the geometry checks


@pytest.fixture(scope="module")
def robot_model() -> mujoco.MjModel:
    spec = scene.build_spec("pick_place.xml")
    return scene.robot_spec(spec, ("cube", "target")).compile()


@pytest.fixture(scope="module")
def placo_ik(robot_model):
    return make_ik_backend("placo", robot_model, posture=READY_POSTURE)


def _random_q(model: mujoco.MjModel, rng: np.random.Generator) -> np.ndarray:
    ranges = scene.joint_ranges(model, scene.ROBOT_JOINTS)
    return rng.uniform(ranges[:, 0], ranges[:, 1])


def _posed(model: mujoco.MjModel, q: np.ndarray, fingers: float) -> mujoco.MjData:
    data = mujoco.MjData(model)
    data.qpos[scene.joint_qpos_indices(model, scene.ROBOT_JOINTS)] = q
    data.qpos[scene.joint_qpos_indices(model, scene.FINGER_JOINTS)] = fingers
    mujoco.mj_kinematics(model, data)
    return data


def _pose_placo(ik, q: np.ndarray, fingers: float) -> None:
    ik.reset(q)
    ik.robot.state.q[ik._finger_idx] = fingers
    ik.robot.update_kinematics()


def test_placo_forward_kinematics_equals_mujoco(robot_model, placo_ik):
    """Every site (TCP, camera optics, flanges, mounts) over random configurations."""
    rng = np.random.default_rng(0)
    for _ in range(25):
        q = _random_q(robot_model, rng)
        fingers = rng.uniform(0.0, 0.0425)
        data = _posed(robot_model, q, fingers)
        _pose_placo(placo_ik, q, fingers)
        for site in range(robot_model.nsite):
            name = robot_model.site(site).name
            pos, rot = placo_ik.frame_pose(name)
            np.testing.assert_allclose(pos, data.site_xpos[site], atol=1e-6, err_msg=name)
            np.testing.assert_allclose(
                rot, data.site_xmat[site].reshape(3, 3), atol=1e-6, err_msg=name
            )


def test_placo_collision_distances_equal_mujoco(robot_model, placo_ik):
    """placo's (coal's) distances on its collision pairs are MuJoCo's, geom for geom: the
    arm pairs as they are, the floor pairs shifted by the floor's offset."""
    arms, floor = collision_groups(robot_model)
    expected = {pair for g in (arms, floor) for pair in group_pairs(robot_model, g)}
    assert len(expected) == len(arms.geoms_a) * len(arms.geoms_b) + len(floor.geoms_a)
    shift = arms.minimum_distance - floor.minimum_distance
    names = pinocchio_geometry_names(robot_model)
    floor_id = robot_model.geom(scene.FLOOR_GEOM).id
    by_name = {name: geom for geom, name in names.items()} | {scene.FLOOR_GEOM: floor_id}
    objects = placo_ik.robot.collision_model.geometryObjects
    fromto = np.zeros(6)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(20):
        q = 0.5 * _random_q(robot_model, rng) + 0.5 * READY_POSTURE
        data = _posed(robot_model, q, FINGERS)
        _pose_placo(placo_ik, q, FINGERS)
        distances = placo_ik.robot.distances()
        pairs = {(by_name[objects[d.objA].name], by_name[objects[d.objB].name]) for d in distances}
        assert pairs == expected
        for d in distances:
            a, b = by_name[objects[d.objA].name], by_name[objects[d.objB].name]
            mujoco_distance = mujoco.mj_geomDistance(robot_model, data, a, b, 10.0, fromto)
            offset = shift if b == floor_id else 0.0
            assert d.min_distance == pytest.approx(mujoco_distance + offset, abs=1e-5)
            checked += 1
    assert checked == 20 * len(expected)


def test_placo_level_row_is_the_image_roll(robot_model, placo_ik):
    """placo's level task is the same image-roll formula as mink's: its one masked row is the
    roll's gradient, and the row's error is the roll."""
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(8):
        q = 0.5 * _random_q(robot_model, rng) + 0.5 * READY_POSTURE
        _pose_placo(placo_ik, q, FINGERS)
        _, rot = placo_ik.frame_pose(scene.CAMERA_SITE)
        result = image_roll(rot)
        if result is None:
            continue
        roll, gradient = result
        placo_ik._roll_level(rot)
        placo_ik.level_task.update()
        np.testing.assert_allclose(placo_ik.level_task.mask.R_custom_world[0], gradient)
        # placo's error is (target - current): the roll back to level, of opposite sign.
        assert placo_ik.level_task.error()[0] == pytest.approx(-roll, abs=1e-9)
        checked += 1
    assert checked >= 5


def test_asking_for_placo_without_it_says_how_to_install_it():
    """A fresh interpreter whose sys.path hides placo: a clear error, and mink still works."""
    hidden = str(Path(importlib.util.find_spec("placo").origin).parent)
    script = textwrap.dedent(
        f"""
        import sys
        sys.path[:] = [p for p in sys.path if p != {hidden!r}]
        import gymnasium as gym
        import drift_envs
        from drift_envs.errors import MissingDependencyError
        try:
            gym.make("DriftMVS-PickPlace-v0", obs_type="state", ik_backend="placo")
        except MissingDependencyError as exc:
            assert isinstance(exc, ImportError)
            print("ERROR:", exc)
        else:
            raise SystemExit("no error without placo")
        env = gym.make("DriftMVS-PickPlace-v0", obs_type="state")
        env.reset(seed=0)
        env.step(env.action_space.sample())
        print("mink env works")
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    message = result.stdout.split("ERROR:")[1].split("\n")[0]
    assert 'pip install "drift-mvs[placo]"' in message
    assert "placo IK solver" in message and "not installed" in message
    assert "coal" not in message  # placo's own dependencies are not the user's business
    assert "mink env works" in result.stdout


def test_the_placo_backend_runs_without_loading_mink():
    """A placo env and its expert in a fresh interpreter: mink is never imported."""
    code = (
        "import sys, gymnasium as gym, drift_envs\n"
        "env = gym.make('DriftMVS-PickPlace-v0', obs_type='state', ik_backend='placo')\n"
        "expert = drift_envs.make_expert(env)\n"
        "env.reset(seed=0)\n"
        "for _ in range(5):\n"
        "    env.step(expert.act())\n"
        "print('MINK', 'mink' in sys.modules, 'PLACO', 'placo' in sys.modules)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["MINK", "False", "PLACO", "True"]


def _camera_axis(data: mujoco.MjData, site: int) -> np.ndarray:
    return -data.site_xmat[site].reshape(3, 3)[:, 2]  # a MuJoCo camera looks along -z


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def test_backends_agree_on_a_seeded_target_sequence(robot_model):
    """Each backend settles on the same 20 random reachable targets in turn, each from where
    it settled before; MuJoCo's kinematics of both solutions are compared."""
    iks = {
        name: make_ik_backend(name, robot_model, posture=READY_POSTURE)
        for name in ("mink", "placo")
    }
    for ik in iks.values():
        ik.set_posture(ik.settle(PickPlaceTask().start_targets(), steps=400))
    tcp, camera = robot_model.site(scene.TCP_SITE).id, robot_model.site(scene.CAMERA_SITE).id
    rng = np.random.default_rng(10)
    tcp_gaps, axis_gaps, errors = [], [], []
    for _ in range(20):
        tcp_pos, euler, camera_pos = reachable_targets(rng)
        targets = IKTargets(
            tcp_pos, from_relative_euler(euler, GRIPPER_DOWN), camera_pos, opening=0.085
        )
        posed = {
            name: _posed(robot_model, ik.settle(targets, steps=300), 0.0425)
            for name, ik in iks.items()
        }
        mink_data, placo_data = posed["mink"], posed["placo"]
        tcp_gaps.append(np.linalg.norm(mink_data.site_xpos[tcp] - placo_data.site_xpos[tcp]))
        axis_gaps.append(
            _angle_deg(_camera_axis(mink_data, camera), _camera_axis(placo_data, camera))
        )
        errors.append(np.linalg.norm(placo_data.site_xpos[tcp] - tcp_pos))
    print(f"TCP apart up to {1e3 * max(tcp_gaps):.3f} mm, axes up to {max(axis_gaps):.3f} deg")
    assert max(tcp_gaps) < 0.002
    assert max(axis_gaps) < 1.0
    assert np.median(errors) < 0.002  # and they did go to the targets
    assert all(ik.failures == 0 for ik in iks.values())


def test_envs_with_either_backend_follow_the_same_actions_alike():
    """Physics included: the same seeded actions, each held until settled, in two envs."""
    envs = {name: make_env(name) for name in ("mink", "placo")}
    for env in envs.values():
        env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(5):
        action = reduced_action(envs["mink"], *reachable_targets(rng))
        for env in envs.values():
            for _ in range(50):
                env.step(action)
        (mink_tcp, _), (placo_tcp, _) = (env.tcp_pose() for env in envs.values())
        mink_axis, placo_axis = (-env.camera_pose()[1][:, 2] for env in envs.values())
        assert np.linalg.norm(mink_tcp - placo_tcp) < 0.002
        assert _angle_deg(mink_axis, placo_axis) < 1.0
    for env in envs.values():
        env.close()

"""The action-space objects: layouts from the MJCF, both directions of each mapping."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from drift_envs import scene
from drift_envs.action_spaces import (
    ACTION_SPACES,
    EESpace,
    ExpertCommand,
    JointSpace,
    ReducedEESpace,
    make_action_space,
)
from drift_envs.assets import asset_path
from drift_envs.errors import InvalidArgumentError
from drift_envs.rotations import CAMERA_FORWARD, GRIPPER_DOWN, from_relative_euler, level_look_at
from drift_envs.tasks.microwave import COUNTER_HEIGHT, MicrowaveEnv
from tests.envs.helpers import make_env

PI = np.pi
# The bounds the joint space had when they were written out by hand (the xArm7's ranges,
# the +-2 pi joints narrowed to +-pi; rails +-0.37 m).
DOCUMENTED_ARM = [(-PI, PI), (-2.059, 2.0944), (-PI, PI), (-0.19198, 3.927), (-PI, PI),
                  (-1.69297, 3.14159), (-PI, PI)]  # fmt: skip


def _ranges(file: str) -> dict[str, tuple[float, float]]:
    model = mujoco.MjSpec.from_file(str(asset_path(file))).compile()
    return {model.joint(j).name: tuple(model.jnt_range[j]) for j in range(model.njnt)}


def test_joint_bounds_are_read_from_the_mjcf():
    env = make_env(action_space="joint")
    layout = env.action_layout
    arm, rail = _ranges("xarm7.xml"), _ranges("rail.xml")
    expected = [rail["rail"], rail["rail"]]
    for _ in range(2):
        for joint in scene.ARM_JOINTS:
            low, high = arm[joint]
            expected.append((-PI, PI) if high - low > 2 * PI else (low, high))
    expected.append(scene.OPENING_RANGE)
    np.testing.assert_array_equal(np.column_stack([layout.low, layout.high]), expected)
    np.testing.assert_allclose(expected[2:9], DOCUMENTED_ARM)
    assert expected[0] == pytest.approx((-0.37, 0.37))
    assert layout.labels[:3] == ("gripper_rail", "camera_rail", "gripper_arm_joint1")
    assert layout.labels[-2:] == ("camera_arm_joint7", "opening")
    env.close()


def test_end_effector_heights_rise_with_the_rails_and_joint_bounds_do_not():
    env = MicrowaveEnv(obs_type="state", action_space="joint")
    pick = make_env(action_space="joint")
    np.testing.assert_array_equal(env.action_layout.low, pick.action_layout.low)
    for name in ("reduced_ee", "ee"):
        raised = make_action_space(name, env.model, COUNTER_HEIGHT).layout
        flat = make_action_space(name, env.model, 0.0).layout
        shift = raised.low - flat.low
        z = [raised.labels.index("tcp_z"), raised.labels.index("camera_z")]
        np.testing.assert_allclose(shift[z], COUNTER_HEIGHT)
        assert np.count_nonzero(shift) == 2
    env.close()
    pick.close()


def test_spaces_by_name_and_unknown_names():
    assert dict(ACTION_SPACES) == {
        "reduced_ee": ReducedEESpace,
        "ee": EESpace,
        "joint": JointSpace,
    }
    env = make_env()
    with pytest.raises(InvalidArgumentError, match="action_space must be one of"):
        make_action_space("cartesian", env.model, 0.0)
    env.close()


def _command(rng: np.random.Generator) -> ExpertCommand:
    return ExpertCommand(
        tcp_pos=rng.uniform([0.3, -0.2, 0.08], [0.6, 0.2, 0.35]),
        tcp_euler=rng.uniform([-0.3, -0.3, -1.0], [0.3, 0.3, 1.0]),
        camera_pos=rng.uniform([0.65, -0.4, 0.35], [0.85, 0.1, 0.6]),
        opening=float(rng.uniform(0.0, 0.085)),
    )


@pytest.mark.parametrize("name", ["reduced_ee", "ee"])
def test_end_effector_encoders_invert_the_env_side(name):
    """Expert command -> action -> IK targets gives the command back (float32 rounding)."""
    env = make_env(action_space=name, look_at_offset=(0.0, 0.0, -0.05))
    space = env.actions
    encode = space.encoder(env)
    rng = np.random.default_rng(0)
    for _ in range(20):
        command = _command(rng)
        action = encode(command)
        assert action.dtype == np.float32 and action.shape == (space.dim,)
        targets = space.ik_targets(env.action_layout.to_physical(action))
        np.testing.assert_allclose(targets.tcp_pos, command.tcp_pos, atol=1e-6)
        np.testing.assert_allclose(
            targets.tcp_rot, from_relative_euler(command.tcp_euler, GRIPPER_DOWN), atol=1e-6
        )
        np.testing.assert_allclose(targets.camera_pos, command.camera_pos, atol=1e-6)
        assert targets.opening == pytest.approx(command.opening, abs=1e-7)
        if name == "reduced_ee":
            assert targets.camera_rot is None  # the IK points the camera
        else:  # the camera orientation the IK would choose: level, at the look-at point
            look_at = command.tcp_pos + command.tcp_rot() @ env.look_at_offset
            expected = level_look_at(command.camera_pos, look_at)
            np.testing.assert_allclose(targets.camera_rot, expected, atol=1e-5)
            assert targets.camera_rot[2, 0] == pytest.approx(0.0, abs=1e-5)  # image x level
    env.close()


def test_end_effector_servo_targets_carry_the_ik_step_velocity():
    env = make_env()
    env.reset(seed=0)
    physical = env.agent_pos_physical() + np.r_[0.05, 0.0, 0.0, np.zeros(7)]
    q_before = env.ik.q
    servo = env.actions.servo_targets(physical, env.ik)
    np.testing.assert_array_equal(servo.q, env.ik.q)  # the IK's new solution
    np.testing.assert_allclose(servo.velocity, (servo.q - q_before) / env.control_dt)
    assert np.abs(servo.velocity).max() > 0.1  # it did move
    env.close()


def test_joint_space_sends_the_action_as_it_is_and_its_expert_resyncs():
    env = make_env(action_space="joint")
    env.reset(seed=0)
    physical = env.action_layout.to_physical(np.linspace(-0.5, 0.5, 17))
    servo = env.actions.servo_targets(physical, env.ik)
    np.testing.assert_array_equal(servo.q, physical[:-1])
    assert servo.velocity is None and servo.opening == physical[-1]
    encode = env.actions.encoder(env)
    np.testing.assert_allclose(encode.ik.q, env.robot_q())
    # The robot moves elsewhere than the encoder's IK expects: it re-syncs to the measured q.
    far = env.action_layout.to_normalised(np.r_[env.robot_q() + 0.3, 0.085])
    for _ in range(30):
        env.step(np.clip(far, -1, 1).astype(np.float32))
    tcp, _ = env.tcp_pose()
    command = ExpertCommand(tcp, np.zeros(3), env.camera_pose()[0], 0.085)
    action = env.action_layout.to_physical(encode(command))
    assert np.max(np.abs(action[:-1] - env.robot_q())) < 0.1  # one step from where it is
    env.close()


def test_camera_forward_is_the_ee_spaces_reference():
    """Zero camera Euler angles in ``"ee"`` is a level camera looking along world -x."""
    space = make_env(action_space="ee").actions
    physical = np.r_[0.4, 0.0, 0.2, 0.0, 0.0, 0.0, 0.8, 0.0, 0.5, 0.0, 0.0, 0.0, 0.05]
    np.testing.assert_allclose(space.ik_targets(physical).camera_rot, CAMERA_FORWARD)

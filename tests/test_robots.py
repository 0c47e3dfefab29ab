"""The plugin's LeRobot robots (`viper_aloha_sim`, `viper_mock`): LeRobot's robot interface over
the real simulator, registered for `--robot.type`."""

import threading

import numpy as np
import pytest
from gym_aloha.constants import JOINTS
from lerobot.robots.config import RobotConfig
from lerobot.robots.utils import make_robot_from_config

from lerobot_policy_viper.deploy import ViperAlohaSim, ViperAlohaSimConfig, ViperMock, ViperMockConfig
from lerobot_policy_viper.tasks.env import AlohaTaskEnv


def test_robot_types_are_registered():
    assert {"viper_aloha_sim", "viper_mock"} <= set(RobotConfig.get_known_choices())
    assert isinstance(make_robot_from_config(ViperMockConfig()), ViperMock)
    assert isinstance(make_robot_from_config(ViperAlohaSimConfig()), ViperAlohaSim)


def test_sim_robot_is_the_task_env_behind_lerobots_robot_interface():
    robot = make_robot_from_config(ViperAlohaSimConfig(seed=100_003, image_height=48, image_width=64, max_steps=5))
    robot.connect()
    env = AlohaTaskEnv("TransferCube-v0", observation_height=48, observation_width=64)
    expected, _ = env.reset(seed=100_003)
    obs = robot.get_observation()
    assert list(obs) == list(robot.observation_features)
    np.testing.assert_array_equal([obs[j] for j in JOINTS], expected["agent_pos"])
    np.testing.assert_array_equal(obs["top"], expected["pixels"]["top"])
    action = dict(zip(JOINTS, expected["agent_pos"], strict=True))
    for i in range(7):  # actions past max_steps are ignored
        robot.send_action(action)
        if i < 5:
            expected, *_ = env.step(np.array(list(action.values())))
    assert robot.steps == 5 and robot.done
    np.testing.assert_array_equal([robot.get_observation()[j] for j in JOINTS], expected["agent_pos"])
    robot.disconnect()
    env.close()
    assert not robot.is_connected


def test_sim_robot_renders_in_the_thread_that_drives_it():
    """LeRobot's robot client connects in its main thread and acts in its control-loop thread;
    an EGL context made current in one thread cannot render in another (EGL_BAD_ACCESS)."""
    robot = make_robot_from_config(ViperAlohaSimConfig(image_height=32, image_width=48))
    robot.connect()
    result = {}

    def drive():
        obs = robot.get_observation()
        result["obs"] = robot.send_action({j: obs[j] for j in JOINTS})
        robot.disconnect()

    t = threading.Thread(target=drive)
    t.start()
    t.join()
    assert set(result["obs"]) == set(JOINTS)


def test_robot_actions_are_checked_naming_the_joint():
    robot = make_robot_from_config(ViperMockConfig(n_joints=2, cameras={"front": [16, 24]}))
    robot.connect()
    with pytest.raises(KeyError, match="joint_1.pos"):
        robot.send_action({"joint_0.pos": 0.0})
    with pytest.raises(ValueError, match="joint_0.pos"):
        robot.send_action({"joint_0.pos": float("nan"), "joint_1.pos": 0.0})
    assert robot.get_observation()["front"].shape == (16, 24, 3)


@pytest.mark.parametrize("kw, match", [({"n_joints": 0}, "n_joints"), ({"cameras": {"wrist": [4, 96]}}, "wrist")])
def test_mock_robot_config_is_validated(kw, match):
    with pytest.raises(ValueError, match=match):
        ViperMockConfig(**kw)


def test_lerobot_rollout_can_hold_both_robots():
    """LeRobot 0.7.1's rollout holds the robot while it waits for actions (`ThreadSafeRobot.hold`):
    the simulated ALOHA by a command hold that leaves the simulation where it is (it advances
    only on send_action), the mock arm by resending its last joint position targets."""
    from lerobot.rollout.robot_wrapper import ThreadSafeRobot

    sim = ThreadSafeRobot(make_robot_from_config(ViperAlohaSimConfig(image_height=32, image_width=48, max_steps=5)))
    sim.inner.connect()
    sim.configure_hold()
    before = sim.get_observation()
    sim.hold()
    assert sim.supports_command_hold and sim.inner.steps == 0
    np.testing.assert_array_equal(sim.get_observation()["top"], before["top"])
    sim.inner.disconnect()

    mock = ThreadSafeRobot(make_robot_from_config(ViperMockConfig(n_joints=2, cameras={"front": [16, 24]})))
    mock.inner.connect()
    mock.configure_hold()
    mock.get_observation()
    mock.send_action({"joint_0.pos": 0.5, "joint_1.pos": -0.25})
    mock.hold()
    assert mock.supports_position_hold and mock.inner.position.tolist() == [0.5, -0.25]


def test_lerobots_sim_robot_runs_the_viper_aloha_env_with_the_datasets_joint_names():
    """`--robot.type=sim --robot.env.type=viper_aloha` (LeRobot 0.7.1's sim env as a robot) with
    this package's env: the recorded datasets' joint names for state and action, the top camera."""
    from lerobot.envs import EnvConfig
    from lerobot.robots.sim_robot import SimRobotConfig

    env = EnvConfig.get_choice_class("viper_aloha")(observation_height=32, observation_width=48)
    robot = make_robot_from_config(SimRobotConfig(env=env))
    try:
        robot.connect()
        obs = robot.get_observation()
        assert list(robot.action_features) == list(JOINTS) and [k for k in obs if k in JOINTS] == list(JOINTS)
        assert obs["top"].shape == (32, 48, 3) and robot.descriptor.semantics == "viper_aloha-position-v1"
        robot.send_action({j: obs[j] for j in JOINTS})
    finally:
        robot.disconnect()

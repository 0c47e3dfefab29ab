"""What `import lerobot_policy_viper` (every `lerobot-*` command's plugin discovery) does and does
not do: no simulator until an env is asked for."""

import sys

import pytest
from helpers import run


@pytest.mark.slow
def test_plugin_discovery_loads_no_simulator_until_an_env_is_configured():
    code = """
import sys
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
assert "lerobot_policy_viper" in sys.modules
assert "mujoco" not in sys.modules and "lerobot_policy_viper.tasks.tasks" not in sys.modules, "simulator loaded"
import lerobot_policy_viper.modeling_viper
assert not {"onnx", "onnxruntime", "onnxscript"} & set(sys.modules), "the export extra loaded without runtime='onnx'"
import gymnasium as gym
from lerobot.envs.configs import EnvConfig
from lerobot.robots.config import RobotConfig
assert "viper_aloha" in EnvConfig.get_known_choices() and "viper_mock" in RobotConfig.get_known_choices()
assert "viper_aloha/StackCube-v0" in gym.registry
assert "mujoco" not in sys.modules
cfg = EnvConfig.get_choice_class("viper_aloha")(task="StackCube-v0", obs_type="state")
assert "mujoco" in sys.modules and "observation.environment_state" not in cfg.features
from lerobot_policy_viper.tasks import TASKS
from lerobot_policy_viper.tasks.constants import TASK_NAMES
assert tuple(TASKS) == TASK_NAMES, (tuple(TASKS), TASK_NAMES)
try:
    EnvConfig.get_choice_class("viper_aloha")(task="NoSuchTask-v0")
except ValueError as e:
    assert "NoSuchTask-v0" in str(e) and "StackCube-v0" in str(e)
else:
    raise AssertionError("an unknown task was accepted")
print("OK")
"""
    assert "OK" in run([sys.executable, "-c", code]).stdout


@pytest.mark.slow
def test_the_gym_namespace_registers_the_tasks_in_a_bare_interpreter():
    """What an env worker started by spawn (or lerobot-env-server) does: import the gym id's namespace."""
    code = """
import importlib, gymnasium as gym
importlib.import_module("viper_aloha")
print(sorted(k for k in gym.registry if k.startswith("viper_aloha/")))
"""
    out = run([sys.executable, "-c", code]).stdout
    assert "['viper_aloha/CubeStorage-v0', 'viper_aloha/Insertion-v0', 'viper_aloha/StackCube-v0', " \
           "'viper_aloha/TransferCube-v0']" in out

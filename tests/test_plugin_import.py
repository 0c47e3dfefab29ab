"""What `import lerobot_policy_viper` (every `lerobot-*` command's plugin discovery) does and does
not do: no simulator until an env is asked for, and one line for LeRobot's torchcodec fallback."""

import logging
import sys

import pytest
from helpers import run

from lerobot_policy_viper import compat_lerobot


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


def test_the_torchcodec_fallback_is_one_line_once(monkeypatch, caplog):
    """LeRobot's backend choice when torchcodec is installed but cannot load (no FFmpeg): PyAV,
    and one line in the log however often a command asks, not the load error's page."""
    import importlib

    from lerobot.utils import import_utils

    load_error = RuntimeError("Could not load libtorchcodec.\n" + "\n".join(f"[start of libtorchcodec loading "
                                                                           f"traceback]\nFFmpeg {v} ..." for v in range(4, 9)))
    real_import = importlib.import_module

    def failing_import(name, *args):
        if name == "torchcodec":
            raise load_error
        return real_import(name, *args)

    logger = logging.getLogger("lerobot.utils.import_utils")
    monkeypatch.setattr(logger, "filters", [])  # a fresh process's logger
    compat_lerobot.quiet_torchcodec_fallback()
    monkeypatch.setattr(import_utils.importlib, "import_module", failing_import)
    with caplog.at_level(logging.WARNING):
        backends = [import_utils.get_safe_default_video_backend() for _ in range(3)]
    assert backends == ["pyav"] * 3
    lines = [r.getMessage() for r in caplog.records if r.name == logger.name]
    assert lines == [compat_lerobot.TORCHCODEC_ONE_LINE] and "\n" not in lines[0]
    compat_lerobot.quiet_torchcodec_fallback()  # installing again adds no second filter
    assert sum(isinstance(f, compat_lerobot.OneLineTorchcodecFallback) for f in logger.filters) == 1

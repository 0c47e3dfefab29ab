"""Viper as a LeRobot policy plugin (`--policy.type=viper`).

Importing the package registers `ViperConfig` under the name "viper" (LeRobot's
`register_third_party_plugins()` imports it for every `lerobot-*` command) and lets LeRobot
0.6.1 honour the policy's per-modality data windows (`compat_lerobot`) and read them from memory
(`window_cache`, `LEROBOT_POLICY_VIPER_WINDOW_CACHE=0` turns it off), and decode each video frame
of a dataset once (`frame_cache`, `LEROBOT_POLICY_VIPER_FRAME_CACHE=0` turns it off). It also registers the
task suite (`tasks`): gym ids `viper_aloha/<Task>-v0` and `--env.type=viper_aloha`, and two
hardware-free robots for LeRobot's robot paths (`--robot.type=viper_aloha_sim|viper_mock`); the
simulator (MuJoCo) loads only when an env is configured or created. LeRobot's torchcodec-fallback
warning becomes one line (`compat_lerobot.quiet_torchcodec_fallback`).
Viper behind LeRobot's async policy server: `viper-policy-server` (`deploy.policy_server`).
"""

from . import frame_cache, window_cache
from .configuration_viper import ViperConfig

window_cache.install()
frame_cache.install()

from . import tasks  # noqa: E402, F401  (registers the gym ids and the `viper_aloha` env type)
from .deploy import robots  # noqa: E402, F401  (registers the `viper_aloha_sim` and `viper_mock` robot types)

__all__ = ["ViperConfig"]
__version__ = "0.1.0"

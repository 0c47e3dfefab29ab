"""Viper as a LeRobot policy plugin (`--policy.type=viper`).

Importing the package registers `ViperConfig` under the name "viper" (LeRobot's
`register_third_party_plugins()` imports it for every `lerobot-*` command) and lets LeRobot
0.6.1 honour the policy's per-modality data windows (`compat_lerobot`). It also registers the
task suite (`tasks`): gym ids `viper_aloha/<Task>-v0` and `--env.type=viper_aloha`.
"""

from . import compat_lerobot
from .configuration_viper import ViperConfig

compat_lerobot.install()

from . import tasks  # noqa: E402, F401  (registers the gym ids and the `viper_aloha` env type)

__all__ = ["ViperConfig"]
__version__ = "0.1.0"

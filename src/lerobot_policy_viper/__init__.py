"""Viper as a LeRobot policy plugin (`--policy.type=viper`).

Importing the package registers `ViperConfig` under the name "viper" (LeRobot's
`register_third_party_plugins()` imports it for every `lerobot-*` command); LeRobot itself
resolves the policy's per-modality data windows and reads and decodes them (no LeRobot internal
is patched: docs/machines_and_data_loading.md says what data loading costs). It also registers the
task suite (`tasks`): gym ids `viper_aloha/<Task>-v0` and `--env.type=viper_aloha`, and two
hardware-free robots for LeRobot's robot paths (`--robot.type=viper_aloha_sim|viper_mock`); the
simulator (MuJoCo) loads only when an env is configured or created.
Viper behind LeRobot 0.7.1's remote inference (Zenoh): `viper-policy-server` (`deploy.policy_server`).
"""

from .configuration_viper import ViperConfig

from . import tasks  # noqa: E402, F401  (registers the gym ids and the `viper_aloha` env type)
from .deploy import robots  # noqa: E402, F401  (registers the `viper_aloha_sim` and `viper_mock` robot types)

__all__ = ["ViperConfig"]
__version__ = "0.1.0"

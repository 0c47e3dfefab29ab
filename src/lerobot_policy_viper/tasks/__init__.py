"""ALOHA-style bimanual task suite: Transfer Cube, Bimanual Insertion, Stack Cube, Cube Storage.

Importing this package registers the gym ids `viper_aloha/<Task>-v0` and the LeRobot env type
`viper_aloha` (`--env.type=viper_aloha --env.task=StackCube-v0`) without loading MuJoCo: the
simulator, the tasks and the env load when first used (`AlohaTaskEnv`, `TASKS`, `Task`,
`get_task` are imported on first access), so every `lerobot-*` command that discovers the plugin
but runs no env does not pay for them.

LeRobot 0.7.1 builds its envs in worker processes (forkserver, spawn where there is none) that
import only `lerobot` and, for an id not registered there, the id's namespace: the top-level
package `viper_aloha` (`src/viper_aloha/`), which imports this one.
"""

import importlib

import gymnasium as gym

from .constants import EPISODE_STEPS, TASK_NAMES

for _name in TASK_NAMES:
    if f"viper_aloha/{_name}" not in gym.registry:
        gym.register(id=f"viper_aloha/{_name}", entry_point="lerobot_policy_viper.tasks.env:AlohaTaskEnv",
                     max_episode_steps=EPISODE_STEPS, kwargs={"task": _name})


from . import lerobot_env  # noqa: E402, F401  (registers the LeRobot env type)

_LAZY = {"AlohaTaskEnv": ".env", "TASKS": ".tasks", "Task": ".tasks", "get_task": ".tasks"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["AlohaTaskEnv", "TASKS", "Task", "get_task", "EPISODE_STEPS"]

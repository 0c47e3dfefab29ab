"""ALOHA-style bimanual task suite: Transfer Cube, Bimanual Insertion, Stack Cube, Cube Storage.

Importing this package registers the gym ids `viper_aloha/<Task>-v0` and the LeRobot env type
`viper_aloha` (`--env.type=viper_aloha --env.task=StackCube-v0`) without loading MuJoCo: the
simulator, the tasks and the env load when first used (`AlohaTaskEnv`, `TASKS`, `Task`,
`get_task` are imported on first access), so every `lerobot-*` command that discovers the plugin
but runs no env does not pay for them.

LeRobot 0.7.1 builds its envs in worker processes started by forkserver (spawn where there is none)
that import only `lerobot` and, for an id not registered there, the id's namespace (`viper_aloha`,
which is no module). So importing this package also adds it to the forkserver's preload list: the
forkserver imports it once, and every worker forked from it has the ids registered.
"""

import importlib
import multiprocessing.forkserver

import gymnasium as gym

from .constants import EPISODE_STEPS, TASK_NAMES

for _name in TASK_NAMES:
    if f"viper_aloha/{_name}" not in gym.registry:
        gym.register(id=f"viper_aloha/{_name}", entry_point="lerobot_policy_viper.tasks.env:AlohaTaskEnv",
                     max_episode_steps=EPISODE_STEPS, kwargs={"task": _name})



def _preload_in_forkserver_workers(module: str = __name__) -> None:
    """Add `module` to the forkserver's preload list (keeping what is there, `__main__` by default).
    It applies to a forkserver started afterwards (LeRobot starts it at its first env worker)."""
    preload = list(getattr(multiprocessing.forkserver._forkserver, "_preload_modules", None) or ["__main__"])
    if module not in preload:
        multiprocessing.forkserver.set_forkserver_preload([*preload, module])


_preload_in_forkserver_workers()

from . import lerobot_env  # noqa: E402, F401  (registers the LeRobot env type)

_LAZY = {"AlohaTaskEnv": ".env", "TASKS": ".tasks", "Task": ".tasks", "get_task": ".tasks"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["AlohaTaskEnv", "TASKS", "Task", "get_task", "EPISODE_STEPS"]

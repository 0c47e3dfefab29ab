"""ALOHA-style bimanual task suite: Transfer Cube, Bimanual Insertion, Stack Cube, Cube Storage.

Importing this package registers the gym ids `viper_aloha/<Task>-v0` and the LeRobot env type
`viper_aloha` (`--env.type=viper_aloha --env.task=StackCube-v0`).
"""

import gymnasium as gym

from .constants import EPISODE_STEPS
from .env import AlohaTaskEnv
from .tasks import TASKS, Task, get_task

for _name in TASKS:
    if f"viper_aloha/{_name}" not in gym.registry:
        gym.register(id=f"viper_aloha/{_name}", entry_point="lerobot_policy_viper.tasks.env:AlohaTaskEnv",
                     max_episode_steps=EPISODE_STEPS, kwargs={"task": _name})

from . import lerobot_env  # noqa: E402, F401  (registers the LeRobot env type)

__all__ = ["AlohaTaskEnv", "TASKS", "Task", "get_task", "EPISODE_STEPS"]

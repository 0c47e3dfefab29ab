"""The gym namespace of the task suite (`viper_aloha/<Task>-v0`): LeRobot's env workers import a gym
id's namespace before `gym.make`, wherever they start (forkserver, spawn, `lerobot-env-server`);
importing it registers the ids, as `import lerobot_policy_viper` does."""

from lerobot_policy_viper import tasks  # noqa: F401

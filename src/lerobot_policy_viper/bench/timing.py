"""ms per action of trained checkpoints, every policy measured in the same process and the same
closed loop (`tasks.closed_loop.run_episode`): preprocessing, `select_action` and postprocessing,
amortised over the steps of an episode (a chunking policy pays its query once per chunk)."""

import statistics
from pathlib import Path

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from ..tasks.closed_loop import make_env, run_episode
from ..tasks.recording import Recording


def load_policy(checkpoint: Path, overrides: dict | None = None):
    """Any LeRobot checkpoint (Viper, ACT, DP), with config overrides (e.g. n_action_steps=1)."""
    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    for name, value in (overrides or {}).items():
        setattr(cfg, name, value)
    policy = get_policy_class(cfg.type).from_pretrained(checkpoint, config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    return policy, pre, post


def ms_per_action(checkpoint: Path, task: str, data: Path, overrides: dict | None = None, steps: int = 200,
                  seed: int = 10**6) -> dict:
    """Mean and 95th percentile ms per action over `steps` closed-loop steps, and the parameters."""
    policy, pre, post = load_policy(checkpoint, overrides)
    env = make_env(task, policy.config.input_features, Recording.read(data))
    times = []
    while len(times) < steps:
        times += run_episode(policy, pre, post, env, seed, max_steps=steps - len(times)).ms_per_action
        seed += 1
    env.close()
    times.sort()
    return {"ms_per_action_mean": round(statistics.fmean(times), 2),
            "ms_per_action_p95": round(times[int(0.95 * (len(times) - 1))], 2),
            "params": sum(p.numel() for p in policy.parameters()), "torch_threads": torch.get_num_threads()}

"""Load a trained Viper checkpoint and run it in closed loop on a viper_aloha task.

    .venv/bin/python examples/control_loop.py --checkpoint outputs/demo/train/checkpoints/last/pretrained_model \
        --dataset outputs/demo/data/TransferCube-v0
"""

import argparse
import statistics
from pathlib import Path

from lerobot.policies.factory import make_pre_post_processors

from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.tasks.closed_loop import make_env, run_episode
from lerobot_policy_viper.tasks.recording import Recording


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--dataset", type=Path, default=None, help="the training data, to render as it was recorded")
    ap.add_argument("--task", default="TransferCube-v0")
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--max-steps", type=int, default=None, help="stop the episode here (default: the task's limit)")
    args = ap.parse_args()
    if args.max_steps is not None and args.max_steps < 1:
        ap.error(f"--max-steps must be >= 1, got {args.max_steps}")

    policy = ViperPolicy.from_pretrained(args.checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(args.checkpoint))
    # The env observes what the policy reads (camera + joints, or joints + object poses), rendered
    # as the dataset was; run_episode resets the policy's histories, feature cache and action queue.
    env = make_env(args.task, policy.config.input_features, Recording.read(args.dataset) if args.dataset else None)
    limit = {"max_steps": args.max_steps} if args.max_steps else {}
    episode = run_episode(policy, pre, post, env, seed=args.seed, **limit)
    env.close()
    print(f"{'success' if episode.success else 'failure'} after {episode.steps} steps (max reward "
          f"{episode.max_reward:.0f}), {statistics.median(episode.ms_per_action):.1f} ms per action")


if __name__ == "__main__":
    main()

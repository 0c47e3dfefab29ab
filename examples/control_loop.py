"""Load a trained Viper checkpoint and run it in closed loop on a viper_aloha task.

    .venv/bin/python examples/control_loop.py --checkpoint outputs/demo/train/checkpoints/last/pretrained_model
"""

import argparse
import time
from pathlib import Path

import gymnasium as gym
import torch
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import make_pre_post_processors

import lerobot_policy_viper  # noqa: F401  (registers viper_aloha/*)
from lerobot_policy_viper.modeling_viper import ViperPolicy


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--task", default="TransferCube-v0")
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--render-profile", default="fast", help="the profile the training data was rendered with")
    args = ap.parse_args()

    policy = ViperPolicy.from_pretrained(args.checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(args.checkpoint))
    image = policy.config.image_features.get("observation.images.top")
    kwargs = {"obs_type": "pixels_agent_pos" if image else "state", "render_profile": args.render_profile}
    if image:
        kwargs.update(observation_height=image.shape[1], observation_width=image.shape[2])
    env = gym.make(f"viper_aloha/{args.task}", **kwargs)

    obs, _ = env.reset(seed=args.seed)
    policy.reset()  # clears the proprio history, feature cache and action queue
    for t in range(400):
        start = time.perf_counter()
        with torch.inference_mode():
            action = post(policy.select_action(pre(preprocess_observation(obs))))
        ms = 1000 * (time.perf_counter() - start)
        obs, reward, terminated, truncated, info = env.step(action[0].numpy())
        if t % 50 == 0 or terminated:
            print(f"t={t:3d} reward={reward:.0f} {ms:.1f} ms/action")
        if terminated or truncated:
            break
    print("success" if info["is_success"] else "failure")


if __name__ == "__main__":
    main()

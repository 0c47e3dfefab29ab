"""Push a trained Viper checkpoint (weights, config, processors) to the Hugging Face hub.

Needs network access and a token (`huggingface-cli login`); not run offline or in CI.

    .venv/bin/python examples/push_to_hub.py --checkpoint outputs/demo/train/checkpoints/last/pretrained_model \
        --repo-id your-name/viper_transfer_cube

Others then use it with `lerobot-eval --policy.path=your-name/viper_transfer_cube ...` once this
plugin is installed. `lerobot-train ... --policy.repo_id=your-name/viper_transfer_cube
--policy.push_to_hub=true` pushes at the end of training instead.
"""

import argparse
from pathlib import Path

from lerobot.policies.factory import make_pre_post_processors

from lerobot_policy_viper.modeling_viper import ViperPolicy


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--repo-id", required=True)
    ap.add_argument("--private", action="store_true")
    args = ap.parse_args()

    policy = ViperPolicy.from_pretrained(args.checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(args.checkpoint))
    policy.push_to_hub(args.repo_id, private=args.private)
    pre.push_to_hub(args.repo_id)
    post.push_to_hub(args.repo_id)
    print(f"pushed to https://huggingface.co/{args.repo_id}")


if __name__ == "__main__":
    main()

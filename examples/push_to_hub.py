"""Push a trained Viper checkpoint (weights, config, train config, processors, Viper's model card)
to the Hugging Face hub: the upload `lerobot-train --policy.push_to_hub=true` makes at the end of
training, through the same LeRobot function (`lerobot.common.train_utils.publish_trained_model`).

Needs network access and a token (`huggingface-cli login`); tested offline with the upload
captured (`tests/test_hub.py`).

    .venv/bin/python examples/push_to_hub.py --checkpoint outputs/demo/train/checkpoints/last/pretrained_model \\
        --repo-id your-name/viper_transfer_cube

Others then use it with `lerobot-eval --policy.path=your-name/viper_transfer_cube ...` once this
plugin is installed. `lerobot-train ... --policy.repo_id=your-name/viper_transfer_cube
--policy.push_to_hub=true` pushes at the end of training instead.
"""

import argparse
from pathlib import Path

from lerobot_policy_viper.hub import push_checkpoint


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model folder")
    ap.add_argument("--repo-id", required=True)
    ap.add_argument("--private", action="store_true")
    args = ap.parse_args()
    print(f"pushed to {push_checkpoint(args.checkpoint, args.repo_id, private=args.private)}")


if __name__ == "__main__":
    main()

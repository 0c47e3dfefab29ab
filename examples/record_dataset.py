"""Record scripted demonstrations of a task into a LeRobotDataset, from Python.

    .venv/bin/python examples/record_dataset.py --task StackCube-v0 --episodes 10 --root data/stack
"""

import argparse
from pathlib import Path

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_policy_viper.demos.recorder import RecordingConfig, record_dataset


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="StackCube-v0")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--root", type=Path, default=Path("data/stack_cube"))
    ap.add_argument("--image-size", type=int, nargs=2, default=(96, 128), metavar=("H", "W"))
    args = ap.parse_args()

    summary = record_dataset(RecordingConfig(task=args.task, episodes=args.episodes, root=args.root,
                                             image_size=tuple(args.image_size)))
    print(f"kept {summary.kept}/{summary.attempts} attempts, {summary.frames_per_s:.0f} frames/s")
    ds = LeRobotDataset("local/viper_aloha", root=args.root)
    print(ds)


if __name__ == "__main__":
    main()

"""Dataloader samples/s for Viper's data windows, with and without the LeRobot 0.6.1 compat module.

Without it LeRobot 0.6.1 gives every camera the dense proprio window (-49..+50: 100 decoded frames
per sample); with it the camera gets only the 10 frames Viper uses. The dataset is a synthetic
one recorded like real demonstrations (video storage, 480x640 unless told otherwise). Usage:

    .venv/bin/python benchmarks/bench_dataloader.py [--samples 16] [--height 480 --width 640]
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_viper import compat_lerobot
from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.testing import TOP_CAMERA, make_synthetic_dataset


def samples_per_second(root, repo_id, delta, n_samples, num_workers):
    ds = LeRobotDataset(repo_id=repo_id, root=root, delta_timestamps=delta, return_uint8=True)
    sampler = torch.utils.data.RandomSampler(ds, num_samples=n_samples, generator=torch.Generator().manual_seed(0))
    loader = torch.utils.data.DataLoader(ds, batch_size=1, sampler=sampler, num_workers=num_workers)
    start = time.perf_counter()
    frames = 0
    for batch in loader:
        frames += batch[TOP_CAMERA].shape[1]
    elapsed = time.perf_counter() - start
    return n_samples / elapsed, frames / n_samples


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--storage", choices=["video", "image"], default="video")
    ap.add_argument("--num-workers", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/dataloader.json"))
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        meta = make_synthetic_dataset(root, repo_id="local/bench", n_episodes=2, length=200,
                                      image_size=(args.height, args.width),
                                      use_videos=args.storage == "video").meta
        cfg = ViperConfig(
            input_features={OBS_STATE: PolicyFeature(FeatureType.STATE, (14,)),
                            TOP_CAMERA: PolicyFeature(FeatureType.VISUAL, (3, args.height, args.width))},
            output_features={ACTION: PolicyFeature(FeatureType.ACTION, (14,))}, device="cpu")
        result = {"image": [args.height, args.width], "storage": args.storage, "samples": args.samples,
                  "num_workers": args.num_workers}
        for name, resolver in (("with_compat", compat_lerobot.resolve_delta_timestamps),
                               ("lerobot_0.6.1_as_is", compat_lerobot.lerobot_resolver())):
            rate, frames = samples_per_second(root, "local/bench", resolver(cfg, meta), args.samples, args.num_workers)
            result[name] = {"samples_per_s": round(rate, 2), "camera_frames_per_sample": frames}
            print(name, result[name], flush=True)
        result["speedup"] = round(result["with_compat"]["samples_per_s"] / result["lerobot_0.6.1_as_is"]["samples_per_s"], 1)
    print(json.dumps(result))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

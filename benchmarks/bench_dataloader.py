"""What one Viper camera sample costs the data loader, per decoding path, in one run.

Paths (`--paths`): "as_is" (LeRobot 0.6.1 without the plugin's compat module: every camera gets
the dense proprio window, 100 decoded frames per sample, PyAV), "pyav" and "torchcodec" (the 10
frames Viper uses, decoded by LeRobot with that backend; torchcodec needs system FFmpeg
libraries and is reported as unavailable where it cannot load), "frame_cache_cold" (the plugin's
frame cache from an empty folder: every episode decoded once on first use, included in the
time) and "frame_cache" (the same files, warm). Window cache on throughout, its columns built
before the clock starts; one DataLoader process (`--num-workers 0`), random samples with a fixed
seed, uint8 frames.

    .venv/bin/python benchmarks/bench_dataloader.py [--data <recorded dataset>] [--samples 64] \\
        [--paths as_is pyav torchcodec frame_cache_cold frame_cache] [--note "..."] [--out F]

Without `--data`, a synthetic dataset (video, `--height` x `--width`, 2 episodes of 200 frames) is
made in a temporary folder. Results: one JSON with the command, commit, machine and note.
"""

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_viper import compat_lerobot, frame_cache, window_cache
from lerobot_policy_viper.bench.machine import machine
from lerobot_policy_viper.bench.runner import commit
from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.testing import TOP_CAMERA, make_synthetic_dataset

ROOT = Path(__file__).resolve().parents[1]
PATHS = ("as_is", "pyav", "torchcodec", "frame_cache_cold", "frame_cache")


def torchcodec_loads() -> bool:
    try:
        import torchcodec.decoders  # noqa: F401  (loads the FFmpeg-backed core)
    except Exception:  # noqa: BLE001  (any load failure: not installed, no system FFmpeg, ABI mismatch)
        return False
    return True


def samples_per_second(root, delta, n_samples: int, num_workers: int, backend: str) -> tuple[float, float]:
    ds = LeRobotDataset(repo_id="local/bench", root=root, delta_timestamps=delta, return_uint8=True,
                        video_backend=backend)
    for key in ds.meta.features:  # the window cache's columns, built once per dataset, are not what is timed
        window_cache.columns_of(ds.reader).column(key)
    sampler = torch.utils.data.RandomSampler(ds, num_samples=n_samples, generator=torch.Generator().manual_seed(0))
    loader = torch.utils.data.DataLoader(ds, batch_size=1, sampler=sampler, num_workers=num_workers)
    start = time.perf_counter()
    frames = 0
    for batch in loader:
        frames += batch[TOP_CAMERA].shape[1]
    return n_samples / (time.perf_counter() - start), frames / n_samples


def measure(path: str, root: Path, cfg: ViperConfig, meta, args) -> dict:
    if path == "torchcodec" and not torchcodec_loads():
        return {"unavailable": "torchcodec cannot load here (no system FFmpeg libraries it was built for)"}
    resolver = compat_lerobot.lerobot_resolver() if path == "as_is" else compat_lerobot.resolve_delta_timestamps
    use_cache = path.startswith("frame_cache")
    if path == "frame_cache_cold":
        shutil.rmtree(frame_cache.cache_dir_for(root), ignore_errors=True)
    (frame_cache.install if use_cache else frame_cache.uninstall)()
    try:
        rate, frames = samples_per_second(root, resolver(cfg, meta), args.samples, args.num_workers,
                                          "torchcodec" if path == "torchcodec" else "pyav")
    finally:
        frame_cache.install()
    return {"samples_per_s": round(rate, 2), "ms_per_sample": round(1000 / rate, 2), "camera_frames_per_sample": frames}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="a recorded camera dataset (default: a synthetic one)")
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--num-workers", type=int, default=0)
    ap.add_argument("--paths", nargs="+", default=list(PATHS), choices=PATHS)
    ap.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "dataloader" / "decoding.json")
    args = ap.parse_args()
    if args.data is not None and not (args.data / "meta" / "info.json").is_file():
        sys.exit(f"--data {args.data}: not a LeRobotDataset root (no meta/info.json)")

    with tempfile.TemporaryDirectory() as tmp:
        os.environ[frame_cache.ENV_DIR] = str(Path(tmp) / "frames")  # the run's frame files go with it
        if args.data is None:
            root = Path(tmp) / "ds"
            meta = make_synthetic_dataset(root, repo_id="local/bench", n_episodes=2, length=200,
                                          image_size=(args.height, args.width), use_videos=True).meta
        else:
            # A copy, so that the cold frame cache starts from nothing and the dataset stays untouched.
            root = Path(tmp) / "ds"
            shutil.copytree(args.data, root)
            meta = LeRobotDataset(repo_id="local/bench", root=root).meta
        if TOP_CAMERA not in meta.video_keys:
            sys.exit(f"{args.data}: no video camera {TOP_CAMERA} (keys: {meta.video_keys})")
        h, w, _ = meta.features[TOP_CAMERA]["shape"]
        cfg = ViperConfig(
            input_features={OBS_STATE: PolicyFeature(FeatureType.STATE, (14,)),
                            TOP_CAMERA: PolicyFeature(FeatureType.VISUAL, (3, h, w))},
            output_features={ACTION: PolicyFeature(FeatureType.ACTION, (14,))}, device="cpu")
        result = {"command": "benchmarks/bench_dataloader.py " + " ".join(sys.argv[1:]), "machine": machine(),
                  "commit": commit(), "note": args.note, "image": [h, w], "episodes": meta.total_episodes,
                  "frames": meta.total_frames, "samples": args.samples, "num_workers": args.num_workers, "paths": {}}
        for path in args.paths:
            result["paths"][path] = measure(path, root, cfg, meta, args)
            print(path, result["paths"][path], flush=True)
    print(json.dumps(result["paths"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()

"""What one Viper sample costs LeRobot's data loader, per read path, in one run, and what a
batch's reading adds to a training step.

Windows (`--state-data`, a state-only recording; the windows of `--state-config`'s Viper, the
demo's state preset by default): "lerobot" (LeRobot's reader: a DataLoader batch is one
`__getitems__`, one column-pruned Arrow read per key for the whole batch). Camera (`--data`, a
video recording; the windows of `--camera-config`'s Viper, 10 camera frames per sample): "pyav"
and "torchcodec" (LeRobot's decoding with that backend; torchcodec, LeRobot's default, needs
system FFmpeg libraries and is reported as unavailable where it cannot load). Windows come from
LeRobot's own resolver (`lerobot.datasets.factory.resolve_delta_timestamps`). One DataLoader
process (`--num-workers 0`), batches of each config's `batch_size` (state 32, camera 16;
`--batch-size` overrides), random samples with a fixed seed, uint8 frames; `--repeats` rounds, the
order of the paths alternating, the median reported. Each round also times `--step-steps`
training steps of the config's model on one batch (preprocessor, forward, backward, clipping,
optimizer; no reading), with torch's threads and with one, for each path's share of a step
(`add_shares`).

The plugin's window cache (in-memory columns) and frame cache (each episode decoded once into a
memory-mapped file) were measured against LeRobot 0.7.1 with this script at commit 10e6264 (shares
per round recomputed at d758587; `benchmarks/results/dataloader/caches_0.7.1_2026-12-24.json`)
and removed: neither saved more than a few percent of a step.

    .venv/bin/python benchmarks/bench_dataloader.py [--state-data <state recording>] [--data <camera recording>] \\
        [--samples 640] [--camera-samples 192] [--repeats 3] [--paths ...] [--note "..."] [--out F]

Without `--data` / `--state-data`, a synthetic dataset (2 episodes of 200 frames; video at
`--height` x `--width`) is made in a temporary folder. Results: one JSON with the command,
commit, machine, note, and the load average and busiest processes before and after (`shared_with`).
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_policy_viper.bench.machine import machine
from lerobot_policy_viper.bench.runner import commit
from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.testing import TOP_CAMERA, make_synthetic_dataset

ROOT = Path(__file__).resolve().parents[1]
WINDOW_PATHS = ("lerobot",)
CAMERA_PATHS = ("pyav", "torchcodec")
PATHS = WINDOW_PATHS + CAMERA_PATHS


def torchcodec_loads() -> bool:
    try:
        import torchcodec.decoders  # noqa: F401  (loads the FFmpeg-backed core)
    except Exception:  # noqa: BLE001  (any load failure: not installed, no system FFmpeg, ABI mismatch)
        return False
    return True


def shared_with() -> dict:
    """The load average and the busiest processes (not this one) right now: what else ran."""
    ps = subprocess.run(["ps", "-eo", "pid,pcpu,etime,args", "--sort=-pcpu"], capture_output=True, text=True).stdout
    mine = str(os.getpid())
    busy = [line.strip()[:160] for line in ps.splitlines()[1:] if line.split()[0] != mine][:6]
    return {"loadavg": [round(x, 2) for x in os.getloadavg()], "busiest": busy}


def viper_config(path: Path) -> ViperConfig:
    """The Viper of a lerobot-train config file (its `policy` section)."""
    policy = dict(json.loads(path.read_text())["policy"])
    policy.pop("type", None)
    return ViperConfig(**policy)


def ms_per_sample(root, delta, n_samples: int, batch_size: int, num_workers: int, backend: str) -> tuple[float, float]:
    """(ms per sample, camera frames per sample) of `n_samples` random samples, batched."""
    ds = LeRobotDataset(repo_id="local/bench", root=root, delta_timestamps=delta, return_uint8=True,
                        video_backend=backend)
    sampler = torch.utils.data.RandomSampler(ds, num_samples=n_samples, generator=torch.Generator().manual_seed(0))
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=num_workers)
    frames = 0
    start = time.perf_counter()
    for batch in loader:
        if TOP_CAMERA in batch:
            frames += batch[TOP_CAMERA].shape[0] * batch[TOP_CAMERA].shape[1]
    return 1000 * (time.perf_counter() - start) / n_samples, frames / n_samples


def step_ms(root, delta, config: Path, batch_size: int, n_steps: int, threads: int | None = None) -> float:
    """Median ms of one training step of `config`'s Viper on a batch of `batch_size` (LeRobot's
    preprocessor, forward, backward, gradient clipping, optimizer step; no data reading), with
    torch's threads (`threads`: that many for the step)."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    ds = LeRobotDataset(repo_id="local/bench", root=root, delta_timestamps=delta)
    cfg = viper_config(config)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    optimizer = cfg.get_optimizer_preset().build(policy.parameters())
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))
    raw = next(iter(loader))
    policy.train()
    times, default = [], torch.get_num_threads()
    torch.set_num_threads(threads or default)
    try:
        for _ in range(n_steps + 1):  # the first is warm-up
            start = time.perf_counter()
            loss, _ = policy.forward(pre(dict(raw)))
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
            optimizer.step()
            optimizer.zero_grad()
            times.append(1000 * (time.perf_counter() - start))
    finally:
        torch.set_num_threads(default)
    return statistics.median(times[1:])


def measure(path: str, root: Path, delta: dict, args, n_samples: int, batch_size: int) -> dict:
    """One timed pass of `path`."""
    if path == "torchcodec" and not torchcodec_loads():
        return {"unavailable": "torchcodec cannot load here (no system FFmpeg libraries it was built for)"}
    backend = "pyav" if path == "pyav" else "torchcodec" if torchcodec_loads() else "pyav"
    ms, frames = ms_per_sample(root, delta, n_samples, batch_size, args.num_workers, backend)
    return {"ms_per_sample": round(ms, 3), "camera_frames_per_sample": frames, **({"backend": backend} if frames else {})}


def dataset(data: Path | None, tmp: Path, name: str, image_size) -> tuple[Path, object]:
    """A copy of `data` (the dataset stays untouched), or a synthetic dataset; (root, meta)."""
    root = tmp / name
    if data is None:
        return root, make_synthetic_dataset(root, repo_id="local/bench", n_episodes=2, length=200,
                                            image_size=image_size, use_videos=image_size is not None).meta
    shutil.copytree(data, root)
    return root, LeRobotDataset(repo_id="local/bench", root=root).meta


def median_rows(rounds: list[dict]) -> dict:
    """Per path: the median ms per sample over the rounds, and every round's value."""
    rows = {}
    for path in rounds[0]:
        values = [r[path] for r in rounds]
        if "unavailable" in values[0]:
            rows[path] = values[0]
            continue
        ms = [v["ms_per_sample"] for v in values]
        rows[path] = {"ms_per_sample": round(statistics.median(ms), 3), "rounds_ms": ms,
                      "camera_frames_per_sample": values[0]["camera_frames_per_sample"]}
    return rows


def add_shares(group: dict) -> None:
    """What a batch's reading adds to a training step at num_workers 0, per path: its share of
    reading plus step in each round (reading and step timed in the same round, as the load on a
    shared machine moves between rounds), and the median over the rounds. Contention slows a
    multi-threaded step far more than the one-threaded reading; a one-threaded step slows as the
    reading does, so the share against it carries over to a quiet machine, and a second thread at
    most halves that step (`share_bound_two_threads_pct`)."""
    step = group["step"]
    for row in group["paths"].values():
        if "rounds_ms" not in row:
            continue
        batches = [group["batch_size"] * ms for ms in row["rounds_ms"]]
        for field, steps, scale in (("share_of_step_pct", step["rounds_ms"], 1),
                                    ("share_of_one_thread_step_pct", step["one_thread_rounds_ms"], 1),
                                    ("share_bound_two_threads_pct", step["one_thread_rounds_ms"], 2)):
            shares = [100 * b / (s / scale + b) for b, s in zip(batches, steps, strict=True)]
            row[field] = round(statistics.median(shares), 2)
            row[field.replace("_pct", "_rounds_pct")] = [round(x, 2) for x in shares]
        row["ms_per_batch"] = round(statistics.median(batches), 2)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="a recorded camera dataset (default: a synthetic one)")
    ap.add_argument("--state-data", type=Path, default=None, help="a state-only recording (default: a synthetic one)")
    ap.add_argument("--state-config", type=Path, default=ROOT / "configs" / "viper_cpu_state.json")
    ap.add_argument("--camera-config", type=Path, default=ROOT / "configs" / "viper_cpu_pixels.json")
    ap.add_argument("--samples", type=int, default=640, help="samples per window path and round")
    ap.add_argument("--camera-samples", type=int, default=192, help="samples per camera path and round")
    ap.add_argument("--batch-size", type=int, default=None, help="default: each config's (state 32, camera 16)")
    ap.add_argument("--step-steps", type=int, default=5,
                    help="timed training steps of each config's model per round (0: none), for the data share")
    ap.add_argument("--repeats", type=int, default=3, help="rounds (the order of the paths alternates)")
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--num-workers", type=int, default=0)
    ap.add_argument("--paths", nargs="+", default=list(PATHS), choices=PATHS)
    ap.add_argument("--note", default="", help="what else shared the machine (recorded beside `shared_with`)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "dataloader" / "decoding.json")
    args = ap.parse_args()
    for data in (args.data, args.state_data):
        if data is not None and not (data / "meta" / "info.json").is_file():
            sys.exit(f"--data {data}: not a LeRobotDataset root (no meta/info.json)")

    before = shared_with()
    result = {"command": "benchmarks/bench_dataloader.py " + " ".join(sys.argv[1:]).replace(str(ROOT) + "/", ""),
              "machine": machine(), "commit": commit(), "note": args.note,
              "num_workers": args.num_workers, "repeats": args.repeats}
    with tempfile.TemporaryDirectory() as tmp:
        groups = []
        window_paths = [p for p in args.paths if p in WINDOW_PATHS]
        camera_paths = [p for p in args.paths if p in CAMERA_PATHS]
        if window_paths:
            root, meta = dataset(args.state_data, Path(tmp), "state", None)
            delta = resolve_delta_timestamps(viper_config(args.state_config), meta)
            result["windows"] = {"config": str(args.state_config.resolve().relative_to(ROOT)),
                                 "episodes": meta.total_episodes, "frames": meta.total_frames,
                                 "samples": args.samples, "window_lengths": {k: len(v) for k, v in delta.items()}}
            groups.append(("windows", window_paths, root, delta, args.samples, args.state_config))
        if camera_paths:
            root, meta = dataset(args.data, Path(tmp), "camera", (args.height, args.width))
            if TOP_CAMERA not in meta.video_keys:
                sys.exit(f"{args.data}: no video camera {TOP_CAMERA} (keys: {meta.video_keys})")
            delta = resolve_delta_timestamps(viper_config(args.camera_config), meta)
            result["camera"] = {"config": str(args.camera_config.resolve().relative_to(ROOT)),
                                "image": list(meta.features[TOP_CAMERA]["shape"][:2]), "episodes": meta.total_episodes,
                                "frames": meta.total_frames, "samples": args.camera_samples,
                                "window_lengths": {k: len(v) for k, v in delta.items()}}
            groups.append(("camera", camera_paths, root, delta, args.camera_samples, args.camera_config))
        for name, paths, root, delta, n, config in groups:
            batch_size = args.batch_size or int(json.loads(config.read_text()).get("batch_size", 32))
            result[name]["batch_size"] = batch_size
            rounds = []
            steps, steps_1 = [], []
            for i in range(args.repeats):
                rounds.append({})
                for path in (paths if i % 2 == 0 else paths[::-1]):
                    rounds[-1][path] = measure(path, root, delta, args, n, batch_size)
                    print(name, i, path, rounds[-1][path], flush=True)
                if args.step_steps:
                    steps.append(step_ms(root, delta, config, batch_size, args.step_steps))
                    steps_1.append(step_ms(root, delta, config, batch_size, args.step_steps, threads=1))
                    print(name, i, "step_ms", round(steps[-1], 1), "one thread", round(steps_1[-1], 1), flush=True)
            result[name]["paths"] = median_rows(rounds)
            if steps:
                result[name]["step"] = {"ms": round(statistics.median(steps), 1), "rounds_ms": [round(x, 1) for x in steps],
                                        "threads": torch.get_num_threads(),
                                        "one_thread_ms": round(statistics.median(steps_1), 1),
                                        "one_thread_rounds_ms": [round(x, 1) for x in steps_1]}
                add_shares(result[name])
    result["shared_with"] = {"before": before, "after": shared_with()}
    print(json.dumps({k: result[k]["paths"] for k in ("windows", "camera") if k in result}))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()

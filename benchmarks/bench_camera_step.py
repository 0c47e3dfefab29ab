"""Which CPU model trains a track how fast: a viper-bench track's Viper and ACT training steps
through the benchmark's own lerobot-train command lines (`viper-bench`'s flags, its two loader
workers), beside the speed probe, on the CPU model of the day. The camera track by default;
`--track state` times the state track's cells (joints + object poses) on a state recording, for
comparing the longer grid's cells that trained on different CPU models.

    .venv/bin/python benchmarks/bench_camera_step.py --data outputs/bench/data/TransferCube-v0_cam96x128 \\
        [--steps 30] [--policies viper act] [--variant "viper_g4 --policy.windows_per_sample=4 --batch_size=4"] \\
        [--act-variant "act_bf16 --accelerator.mixed_precision=bf16"] \\
        [--note "nothing else running"]
    .venv/bin/python benchmarks/bench_camera_step.py --track state --data outputs/bench/data/Insertion-v0_state \\
        --steps 60 --log-freq 10

`--variant "NAME FLAGS"` (one quoted argument) adds a run of the camera track's Viper with FLAGS
appended, recorded as NAME (repeatable); `--act-variant "NAME FLAGS"` one of its ACT.
Per-window figures divide a step by batch x `windows_per_sample` (the training windows it trains).

The camera cells of `viper-bench` and `benchmarks/camera_curve.py` ran the same presets at very
different seconds per step on different days; this measures one day's figures so that the days can
be told apart by CPU model (`bench.machine`). One line per run is appended to
`benchmarks/results/camera_step/results.jsonl` (with the track): per policy the mean of LeRobot's logged
`updt_s + data_s` over the log windows after the first, the command's wall-clock, and the probes
(`bench.probe.step_probe`) taken just before. Needs a recorded dataset of the track's inputs: a 96x128
camera one (`viper-record --task TransferCube-v0 --episodes 10 --image-size 96x128`), or for
`--track state` one recorded with `--image-size none`.
"""

import argparse
import datetime
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES

from lerobot_policy_viper.bench.grid import COMMON, POLICIES
from lerobot_policy_viper.bench.machine import cpu_key, machine, machine_info
from lerobot_policy_viper.bench.probe import step_probe
from lerobot_policy_viper.bench.runner import append_jsonl, commit, env_vars, logged_meters
from lerobot_policy_viper.tasks.constants import TOP_CAMERA

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
OUT = ROOT / "benchmarks" / "results" / "camera_step" / "results.jsonl"


def last_flag(flags: list[str], name: str) -> str | None:
    """The value of the last `--<name>=` flag (the one draccus keeps), or None."""
    return next((f.split("=", 1)[1] for f in reversed(flags) if f.startswith(f"--{name}=")), None)


def batch_size(flags: list[str]) -> int:
    """The batch a command line trains with: its --batch_size flag, else its config file's."""
    value = last_flag(flags, "batch_size")
    return int(value) if value is not None else int(json.loads(Path(last_flag(flags, "config_path")).read_text())["batch_size"])


def windows_per_sample(flags: list[str]) -> int:
    """Training windows per sample of a Viper command line (1 for other policies)."""
    return int(last_flag(flags, "policy.windows_per_sample") or 1)


def variant(text: str) -> tuple[str, str]:
    """ "NAME FLAGS..." (one argument, so that argparse never reads a flag as its own option) -> (NAME, FLAGS)."""
    name, _, flags = text.strip().partition(" ")
    if not name or not flags.strip():
        raise argparse.ArgumentTypeError(f"expected \"NAME FLAGS\", got {text!r}")
    return name, flags.strip()


def check_dataset(data: Path, track: str) -> None:
    """Exit naming the missing input when `data` is not a LeRobotDataset of `track`'s inputs."""
    info = data / "meta" / "info.json"
    if not info.is_file():
        sys.exit(f"--data {data}: not a LeRobotDataset root (no meta/info.json)")
    features = json.loads(info.read_text())["features"]
    needed = OBS_ENV_STATE if track == "state" else f"{OBS_IMAGES}.{TOP_CAMERA}"
    if needed not in features:
        sys.exit(f"--data {data}: has no {needed!r}, which the {track} track reads (features: {sorted(features)})")


def train_steps(policy: str, data: Path, steps: int, log_freq: int, extra: tuple[str, ...] = (),
                track: str = "camera") -> dict:
    """`steps` training steps of `policy`'s command line on `track` (with `extra` flags appended);
    its mean step time."""
    flags = [f for f in (*POLICIES[policy].flags[track], *COMMON, *extra) if not f.startswith("--log_freq")]
    batch = batch_size(flags)
    windows = batch * windows_per_sample(flags)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(BIN / "lerobot-train"), *flags, f"--dataset.root={data}", "--dataset.repo_id=local/viper_aloha",
               f"--output_dir={Path(tmp) / 'train'}", f"--steps={steps}", f"--log_freq={log_freq}",
               "--save_checkpoint=false"]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, env=env_vars())
        wall = time.perf_counter() - start
    if proc.returncode:
        sys.exit(f"lerobot-train ({policy}) failed with exit code {proc.returncode}:\n{proc.stderr.decode()[-3000:]}")
    meters = logged_meters(proc.stdout + proc.stderr)
    if not meters:
        sys.exit(f"no updt_s/data_s lines after the first window in {policy}'s output: raise --steps")
    step_s = statistics.mean(u + d for u, d in meters)
    return {"step_s": round(step_s, 3), "batch": batch, "windows_per_step": windows,
            "ms_per_sample": round(1000 * step_s / batch, 1), "ms_per_window": round(1000 * step_s / windows, 1),
            "data_s": round(statistics.mean(d for _, d in meters), 4), "windows": len(meters), "wall_s": round(wall, 1),
            "command": " ".join(cmd).replace(str(ROOT) + "/", "").replace(tmp, "<tmp>")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a recording of the track's inputs (LeRobotDataset root)")
    ap.add_argument("--track", default="camera", choices=["camera", "state"], help="the viper-bench track timed")
    ap.add_argument("--steps", type=int, default=30, help="training steps per policy")
    ap.add_argument("--log-freq", type=int, default=5, help="LeRobot's log window (steps); the first is dropped")
    ap.add_argument("--policies", nargs="+", default=["viper", "act"], choices=list(POLICIES))
    ap.add_argument("--variant", type=variant, action="append", default=[], metavar='"NAME FLAGS"',
                    help="also train the track's Viper with FLAGS appended, recorded as NAME")
    ap.add_argument("--act-variant", type=variant, action="append", default=[], metavar='"NAME FLAGS"',
                    help="the same for the track's ACT")
    ap.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    check_dataset(args.data, args.track)
    if missing := [p for p in args.policies if args.track not in POLICIES[p].flags]:
        sys.exit(f"--policies {missing}: no {args.track}-track command line in viper-bench's grid")
    if args.steps < 2 * args.log_freq:
        sys.exit(f"--steps {args.steps} must be at least twice --log-freq {args.log_freq} (the first window is dropped)")
    probes = step_probe()
    print("probe", probes, flush=True)
    policies = {}
    for policy in args.policies:
        policies[policy] = train_steps(policy, args.data.resolve(), args.steps, args.log_freq, track=args.track)
        print(policy, {k: v for k, v in policies[policy].items() if k != "command"}, flush=True)
    for base, variants in (("viper", args.variant), ("act", args.act_variant)):
        for name, flags in variants:
            policies[name] = {**train_steps(base, args.data.resolve(), args.steps, args.log_freq, tuple(flags.split()),
                                            track=args.track),
                              "flags": flags}
            print(name, {k: v for k, v in policies[name].items() if k != "command"}, flush=True)
    line = {"time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"), "machine": machine(),
            "cpu": cpu_key(machine_info()), "commit": commit(), "note": args.note, "probes": probes,
            "track": args.track, "data": str(args.data), "steps": args.steps, "policies": policies,
            "command": "benchmarks/bench_camera_step.py " + " ".join(sys.argv[1:])}
    if {"viper", "act"} <= set(policies):
        line["viper_over_act"] = round(policies["viper"]["step_s"] / policies["act"]["step_s"], 2)
        line["viper_over_act_per_sample"] = round(policies["viper"]["ms_per_sample"] / policies["act"]["ms_per_sample"], 2)
    if "act" in policies:
        line["per_window_over_act"] = {name: round(p["ms_per_window"] / policies["act"]["ms_per_window"], 2)
                                       for name, p in policies.items() if name != "act"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    append_jsonl(args.out, line)
    print(json.dumps({k: line[k] for k in ("cpu", "probes", "viper_over_act", "viper_over_act_per_sample",
                                           "per_window_over_act") if k in line}))


if __name__ == "__main__":
    main()

"""The demo's training (`make demo`: configs/viper_cpu_state.json, the real lerobot-train) with the
plugin's window cache and with LeRobot 0.6.1's own reader (`LEROBOT_POLICY_VIPER_WINDOW_CACHE=0`),
run after one another in one invocation, in alternating order, so that the two are compared as a
ratio on the same machine state (issue 13: the demo's training time measured again).

    .venv/bin/python benchmarks/bench_demo_train.py --data outputs/demo/data/TransferCube-v0 \\
        [--steps 150] [--repeats 1] [--note "nothing else running"]

Per run: LeRobot's own per-step meters from its log lines (`updt_s`: forward, backward and optimizer;
`data_s`: waiting for the next batch), averaged over the logged windows after the first, and the
wall-clock of the whole command (start-up included). Needs a recorded state dataset (`make demo`
or `viper-record --task TransferCube-v0 --episodes 50`).
"""

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CONFIG = ROOT / "configs" / "viper_cpu_state.json"
METERS = re.compile(rb"updt_s:([0-9.]+) data_s:([0-9.]+)")


def train(data: Path, steps: int, cache: bool, log_freq: int = 25) -> dict:
    """One lerobot-train run of the demo's config; its meters and wall-clock."""
    env = {**os.environ, "LEROBOT_POLICY_VIPER_WINDOW_CACHE": "1" if cache else "0", "HF_HUB_OFFLINE": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(BIN / "lerobot-train"), f"--config_path={CONFIG}", f"--dataset.root={data}",
               f"--output_dir={Path(tmp) / 'train'}", "--policy.device=cpu", f"--steps={steps}",
               f"--log_freq={log_freq}", f"--save_freq={steps}", "--save_checkpoint=false"]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, env=env)
        wall = time.perf_counter() - start
    if proc.returncode:
        sys.exit(f"lerobot-train failed ({proc.returncode}):\n{proc.stderr.decode()[-2000:]}")
    meters = [(float(u), float(d)) for u, d in METERS.findall(proc.stdout + proc.stderr)][1:]  # first window: warm-up
    if not meters:
        sys.exit("no updt_s/data_s lines in lerobot-train's output: raise --steps")
    updt, data_s = statistics.mean(m[0] for m in meters), statistics.mean(m[1] for m in meters)
    return {"window_cache": cache, "steps": steps, "updt_s": round(updt, 3), "data_s": round(data_s, 4),
            "step_s": round(updt + data_s, 3), "data_share_pct": round(100 * data_s / (updt + data_s), 1),
            "wall_s": round(wall, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a recorded state dataset (LeRobotDataset root)")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=1, help="pairs of runs (order alternates)")
    ap.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "demo_train_window_cache.json")
    args = ap.parse_args()
    if not (args.data / "meta" / "info.json").is_file():
        sys.exit(f"--data {args.data}: not a LeRobotDataset root (no meta/info.json)")
    runs = []
    for i in range(args.repeats):
        for cache in ((True, False) if i % 2 == 0 else (False, True)):
            runs.append(train(args.data, args.steps, cache))
            print(runs[-1], flush=True)

    def mean(key, cache):
        return statistics.mean(r[key] for r in runs if r["window_cache"] is cache)

    summary = {"command": "benchmarks/bench_demo_train.py " + " ".join(sys.argv[1:]).replace(str(ROOT) + "/", ""),
               "config": str(CONFIG.relative_to(ROOT)), "note": args.note, "runs": runs,
               "step_s_ratio_reader_over_cache": round(mean("step_s", False) / mean("step_s", True), 2),
               "machine": f"{os.cpu_count()} CPU cores, no GPU"}
    args.out.write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))


if __name__ == "__main__":
    main()

"""What data loading costs the demo's training (`make demo`: configs/viper_cpu_state.json, the real
lerobot-train, or any `--config`) with LeRobot's own (batched) reader and decoder, with no loader
workers and with two, run after one another in one invocation, the order alternating between
repeats, so that they compare as ratios on the same machine state.

    .venv/bin/python benchmarks/bench_demo_train.py --data outputs/demo/data/TransferCube-v0 \\
        [--config configs/viper_cpu_state.json] [--steps 150] [--log-freq 25] [--repeats 1] [--workers 0 2] [--note "..."] [--out F]

Per run: LeRobot's own per-step meters from its log lines (`updt_s`: forward, backward and
optimizer, plus `prep_s`, the preprocessor; `data_s`: waiting for the next batch), averaged over
the logged windows after the first, and the wall-clock of the whole command (start-up included).
With no workers, `data_s` is the whole data cost of a step (`data_s_share_pct` = data_s / step_s).
LeRobot's `data_s` hides what loader workers cost, because they run beside the training step on
the same cores and slow it instead: so the data share of a step at W workers is measured as
1 - updt_s(0 workers) / step_s(W), the part of a step that a step without any concurrent loading
would not spend (`data_share_pct`). Needs a recorded dataset of the config's inputs (`make demo`,
or `viper-record --task TransferCube-v0 --episodes 50 [--image-size 96x128]`). The result records
the load average and the busiest other processes before and after (`shared_with`): other work on
the cores moves every figure. (The plugin's window and frame caches, measured with this script's
cache switch at commits d758587 and b586552, `benchmarks/results/demo_train/window_cache_0.7.1_2026-12-24*.json`,
are gone: with LeRobot 0.7.1's batched reads they saved under 5% of a state-preset step.)
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import re

# LeRobot 0.7's log line: "... data_s:0.012 prep_s:0.001 updt_s:1.234 step_s:1.250 ..." (any order).
METER = {name: re.compile(rb"\b" + name.encode() + rb":([0-9.]+)") for name in ("data_s", "prep_s", "updt_s")}


def logged_meters(output: bytes) -> list[tuple[float, float, float]]:
    """(updt_s, data_s, prep_s) of every log window of a lerobot-train's output after the first
    (warm-up); prep_s (the preprocessor) is 0 where LeRobot does not log it."""
    lines = [line for line in output.splitlines() if METER["updt_s"].search(line) and METER["data_s"].search(line)]
    found = [tuple(float(m.group(1)) if (m := METER[k].search(line)) else 0.0 for k in ("updt_s", "data_s", "prep_s"))
             for line in lines]
    return found[1:]

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CONFIG = ROOT / "configs" / "viper_cpu_state.json"


def shared_with() -> dict:
    """The load average and the busiest processes (not this one) right now: what else ran."""
    ps = subprocess.run(["ps", "-eo", "pid,pcpu,etime,args", "--sort=-pcpu"], capture_output=True, text=True).stdout
    mine = str(os.getpid())
    busy = [line.strip()[:160] for line in ps.splitlines()[1:] if line.split()[0] != mine][:6]
    return {"loadavg": [round(x, 2) for x in os.getloadavg()], "busiest": busy}


def train(config: Path, data: Path, steps: int, workers: int, log_freq: int = 25) -> dict:
    """One lerobot-train run of `config` with `workers` loader workers; its meters and wall-clock."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(BIN / "lerobot-train"), f"--config_path={config}", f"--dataset.root={data}",
               f"--output_dir={Path(tmp) / 'train'}", "--policy.device=cpu", f"--steps={steps}",
               f"--log_freq={log_freq}", f"--save_freq={steps}", "--save_checkpoint=false", f"--num_workers={workers}"]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, env=env)
        wall = time.perf_counter() - start
    if proc.returncode:
        sys.exit(f"lerobot-train failed ({proc.returncode}):\n{proc.stderr.decode()[-2000:]}")
    meters = logged_meters(proc.stdout + proc.stderr)
    if not meters:
        sys.exit("no updt_s/data_s lines in lerobot-train's output: raise --steps")
    updt, data_s, prep_s = (statistics.mean(m[i] for m in meters) for i in range(3))
    updt += prep_s  # the preprocessor (normalisation) is part of the step, not of reading data
    return {"num_workers": workers, "steps": steps, "updt_s": round(updt, 3),
            "data_s": round(data_s, 4), "step_s": round(updt + data_s, 3), "wall_s": round(wall, 1)}


def summarise(runs: list[dict]) -> dict:
    """Per worker count: mean meters, and the data share of a step against the uncontended update
    (the runs with no workers)."""
    rows = {}
    base = [r["updt_s"] for r in runs if r["num_workers"] == 0]
    for workers in sorted({r["num_workers"] for r in runs}):
        same = [r for r in runs if r["num_workers"] == workers]
        row = {k: round(statistics.mean(r[k] for r in same), 4) for k in ("updt_s", "data_s", "step_s", "wall_s")}
        row["data_s_share_pct"] = round(100 * row["data_s"] / row["step_s"], 1)
        if base:
            row["data_share_pct"] = round(100 * (1 - statistics.mean(base) / row["step_s"]), 1)
        rows[f"workers{workers}"] = row
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a recorded dataset (LeRobotDataset root)")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=1, help="rounds of runs (order alternates)")
    ap.add_argument("--log-freq", type=int, default=25, help="lerobot-train's log window (meters after the first)")
    ap.add_argument("--config", type=Path, default=CONFIG, help="a lerobot-train config (default: the demo's)")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2], help="loader worker counts to run")
    ap.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "demo_train" / "data_share.json")
    args = ap.parse_args()
    if not (args.data / "meta" / "info.json").is_file():
        sys.exit(f"--data {args.data}: not a LeRobotDataset root (no meta/info.json)")
    if min(args.workers) < 0:
        sys.exit(f"--workers {args.workers}: worker counts must be >= 0")
    from lerobot_policy_viper.bench.machine import machine
    from lerobot_policy_viper.bench.runner import commit

    runs, before = [], shared_with()
    for i in range(args.repeats):
        for workers in (args.workers if i % 2 == 0 else args.workers[::-1]):
            runs.append(train(args.config.resolve(), args.data, args.steps, workers, args.log_freq))
            print(runs[-1], flush=True)
    summary = {"command": "benchmarks/bench_demo_train.py " + " ".join(sys.argv[1:]).replace(str(ROOT) + "/", ""),
               "config": str(args.config.resolve().relative_to(ROOT)), "note": args.note, "machine": machine(), "commit": commit(),
               "shared_with": {"before": before, "after": shared_with()},
               "summary": summarise(runs), "runs": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))


if __name__ == "__main__":
    main()

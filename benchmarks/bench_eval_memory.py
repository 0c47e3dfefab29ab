"""Peak memory of `lerobot-eval` on the task suite: the env's video frames, not the policy, set it.

    .venv/bin/python benchmarks/bench_eval_memory.py [--checkpoint CKPT --dataset DATA]

Without a checkpoint it records 2 state-only Transfer Cube demos and trains the state preset
(3.3M parameters, `configs/viper_cpu_state.json`) for 5 steps: memory does not depend on how
well the policy acts. Then it runs lerobot-eval under GNU time for each setting and reports the
maximum resident set size (GNU time's "Maximum resident set size", the evaluating process and
its children). Results: benchmarks/results/eval_memory/eval_memory.json.
"""

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from lerobot_policy_viper.bench.machine import machine

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def run(cmd, log: Path) -> str:
    from lerobot_policy_viper.bench.runner import env_vars

    with open(log, "wb") as f:
        proc = subprocess.run([str(c) for c in cmd], stdout=f, stderr=subprocess.STDOUT, env=env_vars())
    text = log.read_text(errors="replace")
    if proc.returncode:
        raise SystemExit(f"failed ({proc.returncode}): {' '.join(map(str, cmd))}\n{text[-3000:]}")
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--dataset", type=Path, default=None)
    ap.add_argument("--settings", default="10:480x640,50:240x320",
                    help="batch_size:video HxW pairs, comma-separated (episodes = batch size)")
    ap.add_argument("--note", default="nothing else running")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "eval_memory" / "eval_memory.json")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="eval_memory_"))
    data, ckpt = args.dataset, args.checkpoint
    if ckpt is None:
        data = tmp / "data"
        run([BIN / "viper-record", "--task", "TransferCube-v0", "--episodes", "2", "--root", data, "--image-size", "none"],
            tmp / "record.log")
        run([BIN / "lerobot-train", f"--config_path={ROOT / 'configs' / 'viper_cpu_state.json'}", f"--dataset.root={data}",
             f"--output_dir={tmp / 'train'}", "--steps=5", "--save_freq=5", "--num_workers=0"], tmp / "train.log")
        ckpt = tmp / "train" / "checkpoints" / "last" / "pretrained_model"
    rows = []
    for setting in args.settings.split(","):
        batch, size = setting.split(":")
        h, w = size.split("x")
        start = time.perf_counter()
        text = run(["/usr/bin/time", "-v", BIN / "lerobot-eval", f"--policy.path={ckpt}", "--policy.device=cpu",
                    "--env.type=viper_aloha", "--env.task=TransferCube-v0", "--env.obs_type=state",
                    f"--env.recording={data}", f"--env.video_height={h}", f"--env.video_width={w}",
                    f"--eval.n_episodes={batch}", f"--eval.batch_size={batch}", "--eval.use_async_envs=false",
                    "--seed=100000", f"--output_dir={tmp / f'eval_{batch}_{size}'}"], tmp / f"eval_{batch}_{size}.log")
        kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", text).group(1))
        rows.append({"episodes": int(batch), "batch_size": int(batch), "video_size": [int(h), int(w)],
                     "peak_rss_gb": round(kb / 1024**2, 2), "wall_s": round(time.perf_counter() - start)})
        print(rows[-1], flush=True)
    result = {"command": "benchmarks/bench_eval_memory.py --settings " + args.settings,
              "policy": "Viper state preset (configs/viper_cpu_state.json), 3.3M parameters",
              "task": "TransferCube-v0, obs_type=state, 400-step episodes",
              "machine": f"{machine()}; {args.note}", "rows": rows}
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""Does the exported policy act as the checkpoint does? `viper-export` of a trained checkpoint, then
the same `lerobot-eval` command line on the checkpoint (PyTorch) and on the exported folder (ONNX
Runtime, its config's `runtime: "onnx"`), episode by episode on the same held-out seeds.

    .venv/bin/python benchmarks/onnx_parity.py \\
        --checkpoint outputs/demo/train/checkpoints/last/pretrained_model \\
        --data outputs/demo/data/TransferCube-v0 [--task TransferCube-v0] [--episodes 50] [--note "..."]

The evaluation is `scripts/demo.py`'s (env viper_aloha on the dataset's recording, seeds 100000+,
10 environments per batch); the observation type follows the checkpoint's inputs. Results: one JSON
(`--out`) with both runtimes' per-episode successes and rewards, whether they are identical, the
export's own check (largest difference from PyTorch on random inputs), the command, commit and
machine.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lerobot_policy_viper.bench.machine import machine
from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.export.onnx_export import export_onnx

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
EVAL_SEED = 100_000


def evaluate(policy: Path, data: Path, task: str, episodes: int, out: Path) -> dict:
    obs_type = "pixels_agent_pos" if ViperConfig.from_pretrained(policy).image_features else "state"
    cmd = [str(BIN / "lerobot-eval"), f"--policy.path={policy}", "--policy.device=cpu", "--env.type=viper_aloha",
           f"--env.task={task}", f"--env.obs_type={obs_type}", f"--env.recording={data}",
           f"--eval.n_episodes={episodes}", f"--eval.batch_size={min(episodes, 10)}", "--eval.use_async_envs=false",
           f"--seed={EVAL_SEED}", f"--output_dir={out}"]
    start = time.perf_counter()
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode:
        sys.exit(f"lerobot-eval failed ({' '.join(cmd)}):\n{proc.stderr[-3000:]}")
    metrics = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]
    return {"command": " ".join(cmd).replace(f"{ROOT}/", ""), "wall_s": round(time.perf_counter() - start),
            "successes": metrics["successes"], "sum_rewards": metrics["sum_rewards"],
            "success_pct": round(100 * sum(metrics["successes"]) / len(metrics["successes"]), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="a Viper `pretrained_model` folder")
    ap.add_argument("--data", type=Path, required=True, help="the dataset it was trained on (its recording)")
    ap.add_argument("--task", default="TransferCube-v0")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "onnx_parity" / "results.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        info = export_onnx(args.checkpoint, tmp / "onnx")
        runs = {name: evaluate(path, args.data, args.task, args.episodes, tmp / f"eval_{name}")
                for name, path in (("torch", args.checkpoint), ("onnx", tmp / "onnx"))}
    rel = str(args.checkpoint.resolve()).replace(f"{ROOT}/", "")
    result = {"what": "lerobot-eval of one checkpoint in PyTorch and exported to ONNX, same seeds",
              "command": " ".join(sys.argv).replace(f"{ROOT}/", ""), "checkpoint": rel, "task": args.task,
              "episodes": args.episodes, "eval_seed": EVAL_SEED, "machine": machine(), "note": args.note,
              "export": {k: info[k] for k in ("opset", "torch", "onnx", "onnxruntime", "max_abs_diff_vs_torch")},
              "identical_successes": runs["torch"]["successes"] == runs["onnx"]["successes"],
              "max_sum_reward_diff": max(abs(a - b) for a, b in zip(runs["torch"]["sum_rewards"],
                                                                    runs["onnx"]["sum_rewards"], strict=True)),
              "runs": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: result[k] for k in ("identical_successes", "max_sum_reward_diff")}),
          {n: r["success_pct"] for n, r in runs.items()})


if __name__ == "__main__":
    main()

"""The paper preset on a CUDA machine, end to end in about 12 minutes: record 50 Transfer Cube
demonstrations at 480x640, train `configs/viper_paper.json` for a fixed 8 minutes, and report
the train step time, ms per action (closed loop, mu = 1) and success on 20 held-out seeds
(100000+), with the card's name.

    .venv/bin/python benchmarks/gpu_paper_preset.py --out outputs/gpu_paper [--minutes 8]
        [--config viper_paper_pool2.json]

The 8 minutes are steps calibrated on the card itself: a 30-step lerobot-train run measures the
step time, then the real run trains for minutes * 60 / step-time steps (both figures reported).
Exits with a clear message (code 3) where there is no CUDA device. The paper preset loads
ImageNet weights for ResNet-18 (torchvision's cache or a download); `--no-pretrained` trains the
backbone from scratch with its own defaults (trained BatchNorm, whole backbone). ACT beside it on
the same card, per step and per query: `benchmarks/bench_policy.py --device cuda` (a few minutes).
"""

import argparse
import json
import re
import shutil
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
TASK = "TransferCube-v0"


def step_seconds(log: Path) -> float:
    """Median of lerobot-train's logged update + data time per step."""
    text = log.read_text(errors="replace")
    values = [float(u) + float(d) for u, d in re.findall(r"updt_s:([0-9.]+).*?data_s:([0-9.]+)", text)]
    if not values:
        raise RuntimeError(f"no step timings in {log}")
    return statistics.median(values[1:] or values)  # the first logged interval includes warm-up


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "gpu_paper")
    ap.add_argument("--minutes", type=float, default=8.0, help="training budget")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--workers", type=int, default=8, help="recording worker processes")
    ap.add_argument("--no-pretrained", action="store_true", help="ResNet-18 from scratch (no weights needed)")
    ap.add_argument("--config", default="viper_paper.json", choices=["viper_paper.json", "viper_paper_pool2.json"],
                    help="preset in configs/ (viper_paper_pool2.json: image_token_pool=2)")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print("gpu_paper_preset: no CUDA device (torch.cuda.is_available() is False); this benchmark measures "
              "the paper preset on a GPU and does nothing on a CPU-only machine.", file=sys.stderr)
        return 3

    from lerobot_policy_viper.bench.runner import BIN, _run
    from lerobot_policy_viper.bench.stats import wilson
    from lerobot_policy_viper.bench.timing import ms_per_action

    args.out.mkdir(parents=True, exist_ok=True)
    data = args.out / "data"
    result = {"card": torch.cuda.get_device_name(0), "task": TASK, "image_size": [480, 640],
              "config": f"configs/{args.config}", "pretrained": not args.no_pretrained}
    common = [f"--config_path={ROOT / 'configs' / args.config}", f"--dataset.root={data}", "--log_freq=10",
              *(["--policy.pretrained_backbone_weights=null"] if args.no_pretrained else [])]
    start = time.perf_counter()
    with open(args.out / "log.txt", "ab") as log:
        if not (data / "meta" / "info.json").is_file():
            _run([BIN / "viper-record", "--task", TASK, "--episodes", str(args.episodes), "--root", data,
                  "--image-size", "480x640", "--workers", str(args.workers)], log)
        result["record_s"] = round(time.perf_counter() - start)

        calib = args.out / "calibration"
        shutil.rmtree(calib, ignore_errors=True)
        with open(args.out / "calibration.log", "wb") as clog:
            _run([BIN / "lerobot-train", *common, f"--output_dir={calib}", "--steps=30", "--save_freq=30"], clog)
        s_step = step_seconds(args.out / "calibration.log")
        steps = max(10, int(args.minutes * 60 / s_step))
        result.update(calibrated_s_per_step=round(s_step, 4), steps=steps)

        train = args.out / "train"
        shutil.rmtree(train, ignore_errors=True)
        t0 = time.perf_counter()
        with open(args.out / "train.log", "wb") as tlog:
            _run([BIN / "lerobot-train", *common, f"--output_dir={train}", f"--steps={steps}", f"--save_freq={steps}"],
                 tlog)
        result.update(train_wall_s=round(time.perf_counter() - t0), s_per_step=round(step_seconds(args.out / "train.log"), 4))
        ckpt = train / "checkpoints" / "last" / "pretrained_model"

        evaluation = args.out / "eval"
        shutil.rmtree(evaluation, ignore_errors=True)
        _run([BIN / "lerobot-eval", f"--policy.path={ckpt}", "--policy.device=cuda", "--env.type=viper_aloha",
              f"--env.task={TASK}", "--env.obs_type=pixels_agent_pos", f"--env.recording={data}",
              f"--eval.n_episodes={args.eval_episodes}", "--eval.batch_size=10", "--eval.use_async_envs=false",
              "--seed=100000", f"--output_dir={evaluation}"], log)
    agg = json.loads((evaluation / "eval_info.json").read_text())["overall"]
    k, n = round(agg["pc_success"] * agg["n_episodes"] / 100), agg["n_episodes"]
    result.update(success_pct=round(100 * k / n, 1), successes=k, episodes=n, wilson95_pct=wilson(k, n),
                  **ms_per_action(ckpt, TASK, data), total_wall_s=round(time.perf_counter() - start))
    (args.out / "result.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How fast must an arm's calibration drift before a trained Viper fails? The success of one
checkpoint under `drift` perturbations (`stability.analysis.Perturbation`: the joint targets of one
arm shifted by `rate` x the steps since the onset) at several rates, on seeds outside the failure
monitor's held-out ones. It picks `stability.suite.DRIFT_RATE`: a rate at which some episodes fail
and some do not, so that "will this episode fail" is a question.

    python benchmarks/drift_rates.py --checkpoint CKPT --dataset DATA --task TransferCube-v0 \
        --rates 0 0.0001 0.0002 0.0003 0.0005 0.001 --seeds 6 --out benchmarks/results/failure_monitor/FOLDER/drift_rates.jsonl

One JSON line per episode (task, rate, seed, success, failure step, steps, machine, note).
"""

import argparse
import json
from pathlib import Path

from lerobot_policy_viper.bench.machine import machine
from lerobot_policy_viper.stability.analysis import Perturbation, dataset_env, load_viper
from lerobot_policy_viper.stability.failure_eval import failure_step
from lerobot_policy_viper.tasks.closed_loop import run_episode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--dataset", required=True, help="the recording the checkpoint was trained on")
    ap.add_argument("--task", default="TransferCube-v0")
    ap.add_argument("--arm", default="right", choices=("left", "right"))
    ap.add_argument("--onset", type=int, default=120)
    ap.add_argument("--rates", type=float, nargs="+", required=True, help="rad per step")
    ap.add_argument("--seeds", type=int, default=6, help="seeds 0.. (the held-out ones start at 100000)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--note", default="nothing else running")
    args = ap.parse_args()
    policy, pre, post = load_viper(args.checkpoint)
    env = dataset_env(args.task, policy, args.dataset)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    try:
        for rate in args.rates:
            drift = Perturbation("drift", args.onset, args.arm, (rate,))
            wins = 0
            for seed in range(args.seeds):
                ep = run_episode(policy, pre, post, env, seed, args.steps, override=drift.override)
                wins += ep.success
                row = {"task": args.task, "arm": args.arm, "onset": args.onset, "rate": rate, "seed": seed,
                       "success": ep.success, "failure_step": failure_step(ep.rewards, ep.success), "steps": ep.steps,
                       "max_reward": ep.max_reward, "checkpoint": args.checkpoint, "machine": machine(), "note": args.note}
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")
            print(f"rate {rate:g} rad/step: {wins} / {args.seeds} succeed", flush=True)
    finally:
        env.close()


if __name__ == "__main__":
    main()

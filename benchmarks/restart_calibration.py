"""Can a restart label when a failure became certain? Restart (histories cleared, the simulation
as it was) unperturbed episodes of a checkpoint at several steps: a restart label means something
only where restarts of episodes that succeed also succeed. Where they fail, a failure "certain"
there by restarts is an artefact of the restart (`stability.failure_eval.certain_failure_step`;
drifts are labelled by repairs instead).

    python benchmarks/restart_calibration.py --checkpoint CKPT --dataset DATA --task TransferCube-v0 \\
        --steps-at 120 160 180 210 --seeds 8 --out benchmarks/results/failure_monitor/FOLDER/restart_calibration.jsonl
"""

import argparse
import json
from pathlib import Path

from lerobot_policy_viper.bench.machine import machine
from lerobot_policy_viper.stability.analysis import dataset_env, load_viper
from lerobot_policy_viper.stability.suite import held_out_seeds
from lerobot_policy_viper.tasks.closed_loop import run_episode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--dataset", required=True, help="the recording the checkpoint was trained on")
    ap.add_argument("--task", default="TransferCube-v0")
    ap.add_argument("--steps-at", type=int, nargs="+", required=True, help="restart steps")
    ap.add_argument("--seeds", type=int, default=8, help="held-out seeds from the failure monitor's scored half on")
    ap.add_argument("--first-seed", type=int, default=15, help="offset into the held-out seeds")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--note", default="nothing else running")
    args = ap.parse_args()
    policy, pre, post = load_viper(args.checkpoint)
    env = dataset_env(args.task, policy, args.dataset)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tally = {t: [] for t in args.steps_at}
    try:
        for seed in held_out_seeds(args.first_seed + args.seeds)[args.first_seed:]:
            states = {}

            def snapshot(t, e, states=states):
                if t in tally:
                    states[t] = e.sim.get_state()
                return False

            ep = run_episode(policy, pre, post, env, seed, args.steps, perturb=snapshot)
            restarts = {t: run_episode(policy, pre, post, env, seed, args.steps, start=(t, s)).success
                        for t, s in states.items()}
            for t, ok in restarts.items():
                if ep.success:
                    tally[t].append(ok)
            row = {"task": args.task, "seed": seed, "success": ep.success, "steps": ep.steps,
                   "restart_success": {str(t): ok for t, ok in restarts.items()}, "checkpoint": args.checkpoint,
                   "machine": machine(), "note": args.note}
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")
    finally:
        env.close()
    for t, oks in tally.items():
        print(f"restart at step {t}: {sum(oks)} / {len(oks)} of the successful episodes still succeed")


if __name__ == "__main__":
    main()

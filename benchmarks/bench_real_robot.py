"""ms per action on this CPU for a real-robot shaped Viper: 6 joints, two 96x128 cameras, the CPU
camera preset's transformer (width 256, 4 layers), at mu = 1 (re-plan every step) and mu = 10,
through LeRobot's pre/post-processors as `lerobot-rollout --inference.type=sync` runs it.
LeRobot's ACT with the same inputs and width is timed in the same run for reference (mu = 1, 10
and its whole chunk, 50, the CPU size of `bench.sizes`). Weights are random: latency does not depend on them.

    .venv/bin/python benchmarks/bench_real_robot.py [--steps 300] [--out benchmarks/results/real_robot/latency.json]
"""

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies import make_pre_post_processors, prepare_observation_for_inference
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.bench import sizes
from lerobot_policy_viper.bench.machine import machine

ROOT = Path(__file__).resolve().parents[1]
JOINTS, CAMERAS, SIZE = 6, ("front", "wrist"), (96, 128)
VIPER = {**sizes.VIPER, "device": "cpu"}
ACT = {**sizes.ACT, "device": "cpu"}


def features():
    inputs = {OBS_STATE: PolicyFeature(FeatureType.STATE, (JOINTS,))}
    inputs.update({f"{OBS_IMAGES}.{c}": PolicyFeature(FeatureType.VISUAL, (3, *SIZE)) for c in CAMERAS})
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (JOINTS,))}


def stats():
    unit = {"mean": np.zeros(JOINTS), "std": np.ones(JOINTS), "min": -np.ones(JOINTS), "max": np.ones(JOINTS)}
    img = {"mean": np.full((3, 1, 1), 0.5), "std": np.full((3, 1, 1), 0.25),
           "min": np.zeros((3, 1, 1)), "max": np.ones((3, 1, 1))}
    return {OBS_STATE: unit, ACTION: unit, **{f"{OBS_IMAGES}.{c}": img for c in CAMERAS}}


def raw_frame(rng) -> dict:
    frame = {OBS_STATE: rng.standard_normal(JOINTS).astype(np.float32)}
    frame.update({f"{OBS_IMAGES}.{c}": rng.integers(0, 256, (*SIZE, 3), dtype=np.uint8) for c in CAMERAS})
    return frame


@torch.no_grad()
def ms_per_action(policy, steps: int) -> dict:
    """Per control tick: observation -> preprocessor -> select_action -> postprocessor."""
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats())
    policy.eval()
    policy.reset()
    rng, times = np.random.default_rng(0), []
    for i in range(steps + 10):
        frame = raw_frame(rng)
        start = time.perf_counter()
        post(policy.select_action(pre(prepare_observation_for_inference(frame, torch.device("cpu")))))
        if i >= 10:  # warm-up
            times.append(1000 * (time.perf_counter() - start))
    return {"median_ms": round(statistics.median(times), 2), "mean_ms": round(statistics.mean(times), 2),
            "p95_ms": round(float(np.percentile(times, 95)), 2), "max_ms": round(max(times), 2)}


def build(kind: str, mu: int):
    inputs, outputs = features()
    torch.manual_seed(0)
    if kind == "viper":
        return ViperPolicy(ViperConfig(input_features=inputs, output_features=outputs, **{**VIPER, "n_action_steps": mu}))
    return ACTPolicy(ACTConfig(input_features=inputs, output_features=outputs, **{**ACT, "n_action_steps": mu}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "real_robot" / "latency.json")
    ap.add_argument("--note", default="nothing else running")
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    rows = []
    for kind, mus in (("viper", (1, 10)), ("act", (1, 10, ACT["chunk_size"]))):
        for mu in mus:
            policy = build(kind, mu)
            row = {"policy": kind, "mu": mu, "params_M": round(sum(p.numel() for p in policy.parameters()) / 1e6, 2),
                   **ms_per_action(policy, args.steps)}
            rows.append(row)
            print(row, flush=True)
    result = {"what": "ms per action, 6 joints + two 96x128 cameras, LeRobot pre/post-processors, batch 1",
              "viper_config": VIPER, "act_config": ACT, "steps": args.steps,
              "machine": f"{machine()}, "
                         f"{torch.get_num_threads()} threads", "note": args.note, "rows": rows}
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""Viper through LeRobot's async policy server and robot client, in simulation: success of a
camera checkpoint on held-out seeds when (a) every step is observed in a synchronous loop (as
lerobot-eval runs it), (b) the robot client sends every step (`chunk_size_threshold=1.0`), and
(c) the client sends observations only when its queue runs low (LeRobot's default 0.5), so
Viper's histories hold the steps it did not see (`deploy.policy_server`).

    .venv/bin/python benchmarks/async_sim.py --checkpoint <pretrained_model> --recording <dataset root> \\
        [--seeds 10] [--modes sync dense sparse] [--out benchmarks/results/async_sim/results.jsonl]

The robot is `viper_aloha_sim` (the task behind LeRobot's Robot interface) paced at the task's
50 Hz by the client; the simulation advances only when an action is executed (a real arm would
keep moving while the queue is empty). One line per episode is appended to the results file.
"""

import argparse
import json
import os
import socket
import threading
import time
from pathlib import Path

import torch
from lerobot.async_inference.configs import PolicyServerConfig, RobotClientConfig
from lerobot.async_inference.robot_client import RobotClient
from lerobot.policies import make_pre_post_processors

from lerobot_policy_viper.deploy import ViperAlohaSimConfig
from lerobot_policy_viper.deploy.policy_server import start
from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.tasks.closed_loop import make_env, run_episode
from lerobot_policy_viper.tasks.constants import CONTROL_FPS, EPISODE_STEPS
from lerobot_policy_viper.tasks.recording import Recording
from lerobot_policy_viper.bench.machine import machine

ROOT = Path(__file__).resolve().parents[1]
EVAL_SEED = 100_000
THRESHOLDS = {"dense": 1.0, "sparse": 0.5}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sync_episode(args, recording: Recording, seed: int) -> dict:
    policy = ViperPolicy.from_pretrained(args.checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(args.checkpoint))
    env = make_env(recording.task, policy.config.input_features, recording)
    try:
        ep = run_episode(policy, pre, post, env, seed)
    finally:
        env.close()
    return {"success": ep.success, "max_reward": ep.max_reward, "steps": ep.steps, "observations": ep.steps}


def async_episode(args, recording: Recording, seed: int, mode: str, port: int, servicer) -> dict:
    h, w = recording.camera_size
    robot = ViperAlohaSimConfig(task=recording.task, seed=seed, image_height=h, image_width=w,
                                render_profile=recording.render_profile, max_steps=EPISODE_STEPS)
    client = RobotClient(RobotClientConfig(
        server_address=f"127.0.0.1:{port}", policy_type="viper", pretrained_name_or_path=str(args.checkpoint),
        actions_per_chunk=args.actions_per_chunk, fps=CONTROL_FPS, chunk_size_threshold=THRESHOLDS[mode],
        aggregate_fn_name="latest_only", robot=robot))
    sim = client.robot
    start_t = time.time()
    if not client.start():
        raise RuntimeError("robot client could not reach the policy server")
    threads = [threading.Thread(target=client.receive_actions, daemon=True),
               threading.Thread(target=client.control_loop, kwargs={"task": ""}, daemon=True)]
    for t in threads:
        t.start()
    while not sim.done and time.time() - start_t < args.episode_timeout:
        time.sleep(0.05)
    observed = servicer.observations_placed
    client.stop()
    for t in threads:
        t.join(timeout=10)
    return {"success": sim.success, "max_reward": sim.max_reward, "steps": sim.steps,
            "observations": observed, "chunks": len(servicer._predicted_timesteps),
            "wall_s": round(time.time() - start_t, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--recording", type=Path, required=True, help="the dataset the checkpoint was trained on")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--modes", nargs="+", choices=("sync", "dense", "sparse"), default=["sync", "dense", "sparse"])
    ap.add_argument("--actions-per-chunk", type=int, default=50)
    ap.add_argument("--episode-timeout", type=float, default=120.0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "async_sim" / "results.jsonl")
    ap.add_argument("--note", default="nothing else running")
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    recording = Recording.read(args.recording)
    done = set()
    if args.out.is_file():
        done = {(r["mode"], r["seed"]) for r in map(json.loads, args.out.read_text().splitlines())}
    port = free_port()
    servicer, server = start(PolicyServerConfig(host="127.0.0.1", port=port, fps=CONTROL_FPS, inference_latency=0.0))
    try:
        for mode in args.modes:
            for seed in range(EVAL_SEED, EVAL_SEED + args.seeds):
                if (mode, seed) in done:
                    continue
                row = (sync_episode(args, recording, seed) if mode == "sync"
                       else async_episode(args, recording, seed, mode, port, servicer))
                row = {"mode": mode, "seed": seed, **row, "checkpoint": os.path.relpath(args.checkpoint, ROOT),
                       "machine": machine(), "note": args.note}
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")
                print(row, flush=True)
    finally:
        server.stop(grace=None).wait()


if __name__ == "__main__":
    main()

"""Viper through LeRobot 0.7.1's remote inference (`viper-policy-server`'s runner behind LeRobot's
`PolicyServer`, LeRobot's `RemoteClient` over Zenoh on 127.0.0.1), in simulation: success of a
camera checkpoint on held-out seeds when (a) every step is observed in a synchronous loop (as
lerobot-eval runs it), (b) the client sends every step's observation and executes the first
action of each chunk, and (c) the client sends an observation only when the served chunk of mu
actions is used up, so Viper's histories hold the steps it did not see (`deploy.runner`).

    .venv/bin/python benchmarks/async_sim.py --checkpoint <pretrained_model> --recording <dataset root> \\
        [--seeds 10] [--modes sync dense sparse] [--actions-per-chunk 50] \\
        [--out benchmarks/results/async_sim/results.jsonl]

`--actions-per-chunk` is the server's mu (`--execution.n_action_steps`, at most the horizon). The
robot is `viper_aloha_sim` (the task behind LeRobot's Robot interface), stepped by this script:
each observation carries the robot's step as its cursor, as `lerobot-rollout --inference.type=remote`
sends it, and the simulation advances only when an action is executed (no wall-clock pacing, so
the modes differ only in what the server observed). One line per episode is appended to the results file.
"""

import argparse
import json
import os
import socket
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import torch
from gym_aloha.constants import JOINTS
from lerobot.policies import make_pre_post_processors

from lerobot_policy_viper.bench.machine import machine
from lerobot_policy_viper.deploy import ViperAlohaSimConfig
from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.tasks.closed_loop import make_env, run_episode
from lerobot_policy_viper.tasks.constants import CONTROL_FPS, EPISODE_STEPS, TOP_CAMERA
from lerobot_policy_viper.tasks.recording import Recording

ROOT = Path(__file__).resolve().parents[1]
EVAL_SEED = 100_000
SEMANTICS = "viper_aloha_sim/joint_positions"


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


def start_server(args, endpoint: str):
    """viper-policy-server's server, in this process."""
    from lerobot.remote_inference import ExecutionConfig, ModelConfig
    from lerobot.transport import ZenohConfig

    from lerobot_policy_viper.deploy.policy_server import ViperServerConfig, make_server

    cfg = ViperServerConfig(deployment="viper", model=ModelConfig(repo_or_path=str(args.checkpoint), device="cpu"),
                            semantics=SEMANTICS, state_names=list(JOINTS), action_names=list(JOINTS),
                            execution=ExecutionConfig(n_action_steps=args.actions_per_chunk, action_fps=CONTROL_FPS),
                            zenoh=ZenohConfig(listen_endpoints=[endpoint]))
    server, worker = make_server(cfg)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    return server, worker, thread


def remote_episode(args, recording: Recording, seed: int, mode: str, endpoint: str, runner) -> dict:
    from lerobot.inference import ExecutionMode, ObservationSnapshot
    from lerobot.inference.execution import ChunkRequest
    from lerobot.inference.factory import RemoteInferenceConfig
    from lerobot.policies.rtc.action_queue import QueueSnapshot
    from lerobot.remote_inference import RemoteClient
    from lerobot.robots.utils import make_robot_from_config

    h, w = recording.camera_size
    robot = make_robot_from_config(ViperAlohaSimConfig(task=recording.task, seed=seed, image_height=h, image_width=w,
                                                       render_profile=recording.render_profile, max_steps=EPISODE_STEPS))
    robot.connect()
    client = RemoteClient.connect(RemoteInferenceConfig(endpoint=endpoint, deployment="viper", semantics=SEMANTICS))
    start_t, chunks, queue = time.time(), 0, []
    try:
        caps = client.capabilities
        client.admit(features=caps.features, action_feature=caps.action_feature, semantics=SEMANTICS,
                     action_interval=caps.action_interval, mode="chunk")
        while not robot.done:
            obs = robot.get_observation()
            if mode == "dense" or not queue:
                feats = {"observation.state": np.array([obs[j] for j in JOINTS], dtype=np.float32),
                         f"observation.images.{TOP_CAMERA}": obs[TOP_CAMERA]}
                step = robot.steps
                snap = ObservationSnapshot(feats, time.monotonic(), "", 0, uuid.uuid4().hex, action_cursor=step,
                                           execution_generation=client.generation)
                request = ChunkRequest(snap, QueueSnapshot(client.generation, step, 0, None, None, ()),
                                       uuid.uuid4().hex, client.generation, ExecutionMode.CHUNK, 0, time.monotonic())
                queue = list(client.infer(request).canonical_actions.numpy())
                chunks += 1
            robot.send_action(dict(zip(JOINTS, queue.pop(0).tolist(), strict=True)))
        observed = len(runner.placed_steps)  # before close: a session's end resets the runner
    finally:
        client.close()
        robot.disconnect()
    return {"success": robot.success, "max_reward": robot.max_reward, "steps": robot.steps,
            "observations": observed, "chunks": chunks, "wall_s": round(time.time() - start_t, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--recording", type=Path, required=True, help="the dataset the checkpoint was trained on")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--modes", nargs="+", choices=("sync", "dense", "sparse"), default=["sync", "dense", "sparse"])
    ap.add_argument("--actions-per-chunk", type=int, default=50, help="mu served per chunk (at most the horizon)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "async_sim" / "results.jsonl")
    ap.add_argument("--note", default="nothing else running")
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    recording = Recording.read(args.recording)
    done = set()
    if args.out.is_file():
        done = {(r["mode"], r["seed"]) for r in map(json.loads, args.out.read_text().splitlines())}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = None
    try:
        for mode in args.modes:
            for seed in range(EVAL_SEED, EVAL_SEED + args.seeds):
                if (mode, seed) in done:
                    continue
                if mode != "sync" and server is None:
                    server, worker, _ = start_server(args, endpoint)
                row = (sync_episode(args, recording, seed) if mode == "sync"
                       else remote_episode(args, recording, seed, mode, endpoint, worker.runner))
                row = {"mode": mode, "seed": seed, **row, "checkpoint": os.path.relpath(args.checkpoint, ROOT),
                       "machine": machine(), "note": args.note}
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")
                print(row, flush=True)
    finally:
        if server is not None:
            server.stop(reason="benchmark done")


if __name__ == "__main__":
    main()

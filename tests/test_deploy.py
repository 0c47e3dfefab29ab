"""Viper on LeRobot's robot paths: its async policy server and robot client over real gRPC on
localhost, with a real checkpoint from a small `lerobot-train` run on a 6-joint, two-camera
(96x128 front, 72x96 wrist) dataset, driven through the plugin's mock robot."""

import logging
import socket
import threading
import time

import numpy as np
import pytest
import torch
from helpers import BIN, run, small_cli_flags

pytest.importorskip("grpc", reason="lerobot[async] (grpcio) is part of the test extra")

from lerobot.async_inference.configs import PolicyServerConfig, RobotClientConfig  # noqa: E402
from lerobot.async_inference.constants import SUPPORTED_POLICIES  # noqa: E402
from lerobot.async_inference.helpers import (  # noqa: E402
    RemotePolicyConfig,
    TimedObservation,
    map_robot_keys_to_lerobot_features,
)
from lerobot.async_inference.robot_client import RobotClient  # noqa: E402
from lerobot.policies import make_pre_post_processors, prepare_observation_for_inference  # noqa: E402
from lerobot.robots.utils import make_robot_from_config  # noqa: E402
from lerobot.transport import services_pb2  # noqa: E402

from lerobot_policy_viper.deploy import ViperMockConfig  # noqa: E402
from lerobot_policy_viper.deploy.policy_server import ViperPolicyServer, ViperPolicyServerConfig, start  # noqa: E402
from lerobot_policy_viper.modeling_viper import ViperPolicy  # noqa: E402
from lerobot_policy_viper.testing import make_synthetic_dataset  # noqa: E402

pytestmark = pytest.mark.slow  # trains a checkpoint with lerobot-train
CAMERAS = {"front": (96, 128), "wrist": (72, 96)}
JOINTS = [f"joint_{i}.pos" for i in range(6)]
CHUNK = 8  # the small config's horizon N


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A real Viper checkpoint (4 lerobot-train steps) for 6 joints and two cameras of different sizes."""
    tmp = tmp_path_factory.mktemp("deploy")
    make_synthetic_dataset(tmp / "data", repo_id="local/mock", n_episodes=2, length=40, state_dim=6,
                           env_dim=None, cameras=CAMERAS, state_names=JOINTS, fps=30)
    run([BIN / "lerobot-train", "--dataset.repo_id=local/mock", f"--dataset.root={tmp / 'data'}",
         "--policy.type=viper", *small_cli_flags(), "--steps=4", "--batch_size=2", "--num_workers=0",
         "--save_freq=4", "--log_freq=2", f"--output_dir={tmp / 'train'}", "--wandb.enable=false"])
    return tmp / "train" / "checkpoints" / "last" / "pretrained_model"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Context:
    peer = staticmethod(lambda: "test")


def robot():
    r = make_robot_from_config(ViperMockConfig(n_joints=6, cameras={k: list(v) for k, v in CAMERAS.items()}))
    r.connect()
    return r


def serve_checkpoint(checkpoint, robot_, **flags) -> ViperPolicyServer:
    """A ViperPolicyServer with the checkpoint loaded through its own SendPolicyInstructions."""
    server = ViperPolicyServer(ViperPolicyServerConfig(host="127.0.0.1", port=free_port(), fps=30, **flags))
    server.Ready(services_pb2.Empty(), Context())
    import pickle

    spec = RemotePolicyConfig("viper", str(checkpoint), map_robot_keys_to_lerobot_features(robot_), CHUNK, "cpu")
    server.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(spec)), Context())
    return server


def server_chunk(server, raw_obs: dict, step: int) -> torch.Tensor:
    """Send one observation at `step` (must go) and run the server's inference on it."""
    server._enqueue_observation(TimedObservation(timestamp=time.time(), timestep=step, observation=raw_obs, must_go=True))
    obs = server.observation_queue.get_nowait()
    return torch.stack([a.get_action() for a in server._predict_action_chunk(obs)])


def sync_chunks(checkpoint, observations: list[dict]) -> list[torch.Tensor]:
    """The synchronous loop (LeRobot's `predict_action` path, one observation per step)."""
    policy = ViperPolicy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    policy.reset()
    chunks = []
    for raw in observations:
        frame = {"observation.state": np.array([raw[j] for j in JOINTS], dtype=np.float32),
                 **{f"observation.images.{c}": raw[c] for c in CAMERAS}}
        batch = pre(prepare_observation_for_inference(frame, torch.device("cpu")))
        chunk = policy.predict_action_chunk(batch)
        chunks.append(torch.stack([post(chunk[:, i]) for i in range(chunk.shape[1])], dim=1)[0])
    return chunks


def mock_observations(n: int) -> list[dict]:
    r = robot()
    out = []
    for t in range(n):
        out.append(r.get_observation())
        r.send_action({j: 0.1 * np.sin(0.3 * t + i) for i, j in enumerate(JOINTS)})
    return out


def test_viper_is_registered_with_lerobots_policy_server():
    assert "viper" in SUPPORTED_POLICIES


def test_server_plans_equal_the_synchronous_loops_when_every_step_is_observed(checkpoint):
    observations = mock_observations(14)
    server = serve_checkpoint(checkpoint, robot())
    assert server.serves_viper
    served = [server_chunk(server, raw, step) for step, raw in enumerate(observations)]
    for step, (a, b) in enumerate(zip(served, sync_chunks(checkpoint, observations), strict=True)):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=f"step {step}")


def test_server_holds_unobserved_steps(checkpoint):
    """Sparse observations (steps 0, 4, 5, 11): the server plans as the synchronous loop does on
    the dense sequence in which each missing step holds the latest observation before it."""
    observations = mock_observations(12)
    server = serve_checkpoint(checkpoint, robot())
    sent = [0, 4, 5, 11]
    served = [server_chunk(server, observations[s], s) for s in sent]
    held = [observations[max(s for s in sent if s <= t)] for t in range(12)]
    dense = sync_chunks(checkpoint, held)
    for s, chunk in zip(sent, served, strict=True):
        torch.testing.assert_close(chunk, dense[s], rtol=0, atol=0, msg=f"step {s}")


def test_server_serves_an_onnx_export_with_the_same_chunks(checkpoint, tmp_path):
    """viper-export's folder, served unchanged: ONNX Runtime plans the chunks PyTorch plans."""
    from lerobot_policy_viper.export.onnx_export import export_onnx

    export_onnx(checkpoint, tmp_path / "onnx")
    observations = mock_observations(6)
    torch_server, onnx_server = serve_checkpoint(checkpoint, robot()), serve_checkpoint(tmp_path / "onnx", robot())
    assert onnx_server.policy.onnx_model is not None and torch_server.policy.onnx_model is None
    for step, raw in enumerate(observations):
        a, b = server_chunk(torch_server, raw, step), server_chunk(onnx_server, raw, step)
        assert (a - b).abs().max().item() < 1e-4, step  # unnormalised joint targets


def test_server_failure_monitor_is_off_by_default_and_raises_its_flag(checkpoint, tmp_path, caplog):
    from lerobot_policy_viper.stability.failure_monitor import SIGNALS_V1, Combination, FailureMonitor

    observations = mock_observations(3)
    plain = serve_checkpoint(checkpoint, robot())
    server_chunk(plain, observations[0], 0)
    assert plain.policy.monitor is None and plain.failure_alarm is False
    n = 2 * len(SIGNALS_V1) + 1  # a combination whose score is 0.5 everywhere: above a 0.4 threshold
    Combination([0.0] * n, [0.0] * n, [1.0] * n, threshold=0.4, false_alarm_target=0.1,
                signals=SIGNALS_V1).save(tmp_path / "m.json")
    watched = serve_checkpoint(checkpoint, robot(), failure_monitor=str(tmp_path / "m.json"))
    assert isinstance(watched.policy.monitor, FailureMonitor) and watched.failure_alarm is False
    with caplog.at_level(logging.WARNING):
        server_chunk(watched, observations[0], 0)
    assert watched.failure_alarm is True and any("failure monitor: alarm at step 0" in r.message for r in caplog.records)
    watched._reset_server()
    assert watched.failure_alarm is False


def test_robot_client_drives_a_viper_server_end_to_end(checkpoint):
    """LeRobot's RobotClient and the ViperPolicyServer over gRPC on localhost, as LeRobot's own
    tests/async_inference/test_e2e.py, with a real Viper checkpoint: chunks arrive, the mock
    robot executes them, and the server's histories hold the client's timesteps."""
    port = free_port()
    servicer, server = start(PolicyServerConfig(host="127.0.0.1", port=port, fps=30, inference_latency=0.0))
    client = RobotClient(RobotClientConfig(
        server_address=f"127.0.0.1:{port}", policy_type="viper", pretrained_name_or_path=str(checkpoint),
        actions_per_chunk=CHUNK, fps=30, chunk_size_threshold=0.5,
        robot=ViperMockConfig(n_joints=6, cameras={k: list(v) for k, v in CAMERAS.items()})))
    try:
        assert client.start()
        threads = [threading.Thread(target=client.receive_actions, daemon=True),
                   threading.Thread(target=client.control_loop, kwargs={"task": ""}, daemon=True)]
        for t in threads:
            t.start()
        deadline = time.time() + 60
        while client.robot.steps < 30 and time.time() < deadline:
            time.sleep(0.1)
        assert client.robot.steps >= 30, f"only {client.robot.steps} actions executed in 60 s"
        assert servicer.serves_viper and len(servicer._predicted_timesteps) >= 2
        steps = servicer.policy._state_history.steps
        assert steps == sorted(steps) and steps[-1] > 0  # placed at the client's timesteps
    finally:
        client.stop()
        servicer.stop()
        server.stop(grace=None).wait()


def test_lerobot_rollout_records_an_evaluation_dataset_on_the_mock_robot(checkpoint, tmp_path):
    """LeRobot 0.6.1's synchronous policy path (`lerobot-rollout`, which replaced `lerobot-record
    --policy.path`): a Viper checkpoint on the mock robot (6 joints, cameras 96x128 and 72x96),
    re-planning every 4 steps (mu = 4), writes its evaluation dataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "rollout"
    run([BIN / "lerobot-rollout", "--strategy.type=episodic", f"--policy.path={checkpoint}",
         "--policy.n_action_steps=4", "--robot.type=viper_mock", "--dataset.repo_id=local/rollout_mock",
         f"--dataset.root={root}", "--dataset.num_episodes=1", "--dataset.episode_time_s=3",
         "--dataset.reset_time_s=0", "--dataset.push_to_hub=false", "--dataset.single_task=mock", "--fps=30",
         "--play_sounds=false"], cwd=tmp_path)
    ds = LeRobotDataset(repo_id="local/rollout_mock", root=root)
    assert ds.meta.total_episodes == 1 and ds.meta.total_frames >= 2
    assert ds.meta.features["observation.images.front"]["shape"] == (96, 128, 3)
    assert ds.meta.features["observation.images.wrist"]["shape"] == (72, 96, 3)
    actions = torch.stack([ds[i]["action"] for i in range(len(ds))])
    assert actions.shape == (ds.meta.total_frames, 6) and torch.isfinite(actions).all()

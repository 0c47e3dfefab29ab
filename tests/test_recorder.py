"""viper-record: a real LeRobotDataset on disk, deterministic, never half-written."""

import json
import signal
import subprocess
import time

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from helpers import BIN, SUBPROCESS_ENV, run

from lerobot_policy_viper.demos.recorder import RecordingConfig, record_dataset
from lerobot_policy_viper.demos.scripted import SCRIPT_VERSIONS
from lerobot_policy_viper.tasks.recording import RECORDING_INFO, Recording

VIPER_RECORD = BIN / "viper-record"


def run_cli(*args):
    return run([VIPER_RECORD, *args], check=False)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "stack"
    proc = run_cli("--task", "StackCube-v0", "--episodes", "2", "--root", str(root), "--image-size", "48x64",
                   "--seed", "1", "--render-profile", "fast")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root, proc


@pytest.mark.slow
def test_cli_records_a_dataset_lerobot_loads(recorded):
    root, proc = recorded
    assert "kept 2 of 2 attempts" in proc.stdout
    ds = LeRobotDataset("local/viper_aloha", root=root)
    assert ds.fps == 50 and ds.num_episodes == 2 and ds.num_frames == 800
    assert ds.features["observation.images.top"]["shape"] == (48, 64, 3)
    assert ds.features["observation.images.top"]["dtype"] == "video"
    assert ds.features[OBS_STATE]["shape"] == (14,) and ds.features[ACTION]["shape"] == (14,)
    assert OBS_ENV_STATE not in ds.features  # camera recordings hold no privileged object poses by default
    item = ds[10]
    assert item["observation.images.top"].shape == (3, 48, 64)
    assert item["task"].startswith("Place the blue cube")
    rec = Recording.read(root)
    assert (rec.task, rec.render_profile, rec.image_size, rec.env_state, rec.fps) == ("StackCube-v0", "fast", (48, 64), False, 50)
    assert json.loads((root / RECORDING_INFO).read_text())["script_version"] == SCRIPT_VERSIONS["StackCube-v0"] == 2
    assert not any(p.name.startswith(".") for p in root.parent.iterdir())  # no staging left


ENCODER_CHATTER = ("Svt[", "[mp4 @", "Map:")  # SVT-AV1's banner, libav's muxer, `datasets` progress bars


@pytest.mark.slow
def test_cli_shows_its_progress_and_summary_and_logs_the_encoders_output(recorded, tmp_path):
    root, proc = recorded
    terminal = proc.stdout + proc.stderr
    assert not [line for line in terminal.splitlines() if any(c in line for c in ENCODER_CHATTER)]
    assert "recording StackCube-v0" in proc.stderr and "2/2" in proc.stderr  # the progress bar
    log = root.with_name(f"{root.name}.record.log")
    assert f"encoder and dataset-writer output: {log}" in proc.stdout
    assert "Svt[" in log.read_text()  # the encoder did talk, into the log
    verbose = run_cli("--task", "TransferCube-v0", "--episodes", "1", "--root", str(tmp_path / "v"),
                      "--image-size", "32x48", "--verbose")
    assert verbose.returncode == 0 and "Svt[" in verbose.stdout + verbose.stderr
    assert not (tmp_path / "v.record.log").exists()


@pytest.mark.slow
def test_env_state_is_opt_in_for_camera_recordings_and_always_in_state_ones(tmp_path):
    with_poses = record_dataset(RecordingConfig(task="TransferCube-v0", episodes=1, root=tmp_path / "cam",
                                                image_size=(32, 48), env_state=True), progress=False)
    ds = LeRobotDataset("local/viper_aloha", root=with_poses.root)
    assert ds.features[OBS_ENV_STATE]["shape"] == (7,) and "observation.images.top" in ds.features
    record_dataset(RecordingConfig(task="TransferCube-v0", episodes=1, root=tmp_path / "state", image_size=None),
                   progress=False)
    assert OBS_ENV_STATE in LeRobotDataset("local/viper_aloha", root=tmp_path / "state").features
    with pytest.raises(ValueError, match="env_state=True"):
        RecordingConfig(task="TransferCube-v0", episodes=1, root=tmp_path / "x", image_size=None, env_state=False)
    proc = run_cli("--task", "TransferCube-v0", "--episodes", "1", "--root", str(tmp_path / "cli"),
                   "--image-size", "32x48", "--env-state")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert OBS_ENV_STATE in LeRobotDataset("local/viper_aloha", root=tmp_path / "cli").features


@pytest.mark.slow
def test_env_config_renders_as_the_recording(recorded):
    from lerobot.envs.factory import make_env_config

    cfg = make_env_config("viper_aloha", task="StackCube-v0", recording=str(recorded[0]))
    assert cfg.render_profile == "fast" and (cfg.observation_height, cfg.observation_width) == (48, 64)
    agreeing = make_env_config("viper_aloha", task="StackCube-v0", recording=str(recorded[0]), render_profile="fast",
                               observation_height=48)
    assert agreeing.observation_width == 64
    with pytest.raises(ValueError, match="render_profile='faithful' disagrees with the recording.*'fast'"):
        make_env_config("viper_aloha", task="StackCube-v0", recording=str(recorded[0]), render_profile="faithful")
    with pytest.raises(ValueError, match="observation_height=96 disagrees.*48"):
        make_env_config("viper_aloha", task="StackCube-v0", recording=str(recorded[0]), observation_height=96)
    plain = make_env_config("viper_aloha", task="StackCube-v0")
    assert (plain.render_profile, plain.observation_height, plain.observation_width) == ("fast", 480, 640)
    assert cfg.features["pixels/top"].shape == (48, 64, 3)
    assert cfg.obs_type == "pixels_agent_pos" and "environment_state" not in cfg.features  # camera + joints only
    from lerobot.envs.factory import make_env

    (env,) = (e for suite in make_env(cfg, n_envs=1, use_async_envs=False).values() for e in suite.values())
    obs, _ = env.reset(seed=100_000)
    assert set(obs) == {"observation.images.video", "observation.images.top", "observation.state"}
    assert obs["observation.images.top"].shape == (1, 48, 64, 3)
    env.close()
    with pytest.raises(FileNotFoundError, match="viper_recording.json"):
        make_env_config("viper_aloha", task="StackCube-v0", recording=str(recorded[0].parent))


@pytest.mark.slow
def test_cli_refuses_to_overwrite(recorded):
    root, _ = recorded
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    proc = run_cli("--task", "StackCube-v0", "--episodes", "1", "--root", str(root), "--image-size", "none")
    assert proc.returncode == 2 and "already exists" in proc.stderr and "--overwrite" in proc.stderr
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before


@pytest.mark.slow
def test_cli_unknown_task_lists_valid_ones(tmp_path):
    proc = run_cli("--task", "Stack", "--episodes", "1", "--root", str(tmp_path / "x"))
    assert proc.returncode == 2 and "StackCube-v0" in proc.stderr and "TransferCube-v0" in proc.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_interrupted_run_leaves_nothing_and_says_how_to_restart(tmp_path):
    root = tmp_path / "ds"
    proc = subprocess.Popen([VIPER_RECORD, "--task", "TransferCube-v0", "--episodes", "20", "--root", str(root),
                             "--image-size", "48x64"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=SUBPROCESS_ENV,
                            # a shell's background job ignores SIGINT, and a child inherits that: give it
                            # Ctrl-C's default so the test means the same however pytest was started
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    staging = tmp_path / ".ds.partial"
    deadline = time.time() + 120
    while not (staging / "meta").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and "Run the same command again" in err
    assert not root.exists() and not staging.exists()


def test_too_few_successes_leaves_nothing(tmp_path):
    cfg = RecordingConfig(task="StackCube-v0", episodes=2, root=tmp_path / "ds", image_size=None, seed=0,
                          max_attempts=1)  # seed 0 fails on Stack Cube
    with pytest.raises(RuntimeError, match="Only 0 of 1 attempts"):
        record_dataset(cfg, progress=False)
    assert list(tmp_path.iterdir()) == []


def _table(root):
    ds = LeRobotDataset("local/viper_aloha", root=root)
    return np.stack([ds.hf_dataset[k] for k in (OBS_STATE, ACTION, OBS_ENV_STATE)])


@pytest.mark.slow
def test_deterministic_for_a_seed_whatever_the_workers(tmp_path):
    common = dict(task="StackCube-v0", episodes=2, image_size=None, seed=0)
    a = record_dataset(RecordingConfig(root=tmp_path / "a", workers=1, **common), progress=False)
    b = record_dataset(RecordingConfig(root=tmp_path / "b", workers=2, **common), progress=False)
    assert a.failed_seeds == b.failed_seeds == [0] and a.attempts == b.attempts == 3
    np.testing.assert_array_equal(_table(tmp_path / "a"), _table(tmp_path / "b"))


def test_overwrite_replaces_only_when_asked(tmp_path):
    root = tmp_path / "ds"
    record_dataset(RecordingConfig(task="TransferCube-v0", episodes=1, root=root, image_size=None), progress=False)
    with pytest.raises(FileExistsError):
        record_dataset(RecordingConfig(task="TransferCube-v0", episodes=1, root=root, image_size=None), progress=False)
    record_dataset(RecordingConfig(task="TransferCube-v0", episodes=2, root=root, image_size=None, overwrite=True),
                   progress=False)
    assert LeRobotDataset("local/viper_aloha", root=root).num_episodes == 2

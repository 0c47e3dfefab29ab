"""Helpers shared by the tests (imported as `from helpers import ...`; fixtures live in conftest.py)."""

import os
import subprocess
import sys
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.testing import TOP_CAMERA as IMG
from lerobot_policy_viper.testing import make_synthetic_dataset

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
# The environment of every subprocess the tests start (the real command lines).
SUBPROCESS_ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "TOKENIZERS_PARALLELISM": "false"}

# A Viper config small enough for CPU tests (paper structure, tiny sizes); also as CLI flags.
SMALL = dict(horizon=8, proprio_history=10, image_history_frames=3, image_history_stride=3,
             image_target_steps=(4, 8), dim_model=32, n_heads=4, dim_feedforward=64, n_layers=2,
             joint_embed_dim=8, dropout=0.0)


def run(cmd, timeout: int = 900, check: bool = True, **kw) -> subprocess.CompletedProcess:
    """Run a command line as a user would (from the project root); with `check`, fail the test
    with its output unless it exits 0."""
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=SUBPROCESS_ENV,
                          timeout=timeout, cwd=kw.pop("cwd", ROOT), **kw)
    if check:
        assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-5000:]
    return proc


def small_cli_flags(overrides: dict | None = None) -> list[str]:
    """`SMALL` as lerobot-train `--policy.*` flags (CPU, no hub push)."""
    flags = {**SMALL, "image_target_steps": "[" + ",".join(map(str, SMALL["image_target_steps"])) + "]",
             "device": "cpu", "push_to_hub": "false", **(overrides or {})}
    return [f"--policy.{k}={v}" for k, v in flags.items()]


H_IMG, W_IMG = 64, 96


def make_tiny_dataset(root, n_episodes=3, with_images=True):
    """A real LeRobotDataset (repo id local/tiny): 40-frame episodes, 64x96 top images."""
    return make_synthetic_dataset(root, repo_id="local/tiny", n_episodes=n_episodes,
                                  image_size=(H_IMG, W_IMG) if with_images else None)


def features(state_dim=14, image=(3, H_IMG, W_IMG), env_dim=None, cameras: dict | None = None):
    """Policy features; `cameras` ({key: (3, h, w)}) replaces the single top camera `image`."""
    inputs = {OBS_STATE: PolicyFeature(FeatureType.STATE, (state_dim,))}
    for key, shape in (cameras or ({IMG: image} if image else {})).items():
        inputs[key] = PolicyFeature(FeatureType.VISUAL, shape)
    if env_dim:
        inputs[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (env_dim,))
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (state_dim,))}


def small_config(state_dim=14, image=(3, H_IMG, W_IMG), env_dim=None, cameras=None, **overrides) -> ViperConfig:
    """`SMALL` as a ViperConfig with the given features."""
    inputs, outputs = features(state_dim, image, env_dim, cameras)
    return ViperConfig(input_features=inputs, output_features=outputs, **{**SMALL, "device": "cpu", **overrides})


def random_training_batch(cfg: ViperConfig, batch_size=2, generator=None) -> dict[str, torch.Tensor]:
    g = generator or torch.Generator().manual_seed(0)
    s = cfg.robot_state_feature.shape[0]
    w = len(cfg.state_observation_delta_indices)
    batch = {
        OBS_STATE: torch.randn(batch_size, w, s, generator=g),
        f"{OBS_STATE}_is_pad": torch.zeros(batch_size, w, dtype=torch.bool),
        ACTION: torch.randn(batch_size, len(cfg.action_delta_indices), cfg.action_feature.shape[0], generator=g),
        f"{ACTION}_is_pad": torch.zeros(batch_size, len(cfg.action_delta_indices), dtype=torch.bool),
    }
    for key, ft in cfg.image_features.items():
        t = len(cfg.extero_delta_indices)
        batch[key] = torch.randn(batch_size, t, *ft.shape, generator=g)
        batch[f"{key}_is_pad"] = torch.zeros(batch_size, t, dtype=torch.bool)
    if cfg.env_state_feature is not None:
        e = cfg.env_state_feature.shape[0]
        t = len(cfg.extero_delta_indices)
        batch[OBS_ENV_STATE] = torch.randn(batch_size, t, e, generator=g)
        batch[f"{OBS_ENV_STATE}_is_pad"] = torch.zeros(batch_size, t, dtype=torch.bool)
    return batch

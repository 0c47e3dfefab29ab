"""Shared fixtures: tiny real LeRobotDatasets written to a temp dir, and small Viper configs."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_policy_viper.configuration_viper import ViperConfig

IMG = "observation.images.top"
H_IMG, W_IMG = 64, 96


def make_tiny_dataset(root, n_episodes=3, length=40, state_dim=14, env_dim=7, use_videos=False, seed=0,
                      with_images=True):
    """A real LeRobotDataset: smooth state/action trajectories, small top images, env state."""
    features = {
        OBS_STATE: {"dtype": "float32", "shape": (state_dim,), "names": None},
        OBS_ENV_STATE: {"dtype": "float32", "shape": (env_dim,), "names": None},
        IMG: {"dtype": "video" if use_videos else "image", "shape": (H_IMG, W_IMG, 3),
              "names": ["height", "width", "channels"]},
        ACTION: {"dtype": "float32", "shape": (state_dim,), "names": None},
    }
    if not with_images:
        features.pop(IMG)
    ds = LeRobotDataset.create("local/tiny", fps=50, features=features, root=root, use_videos=use_videos)
    rng = np.random.default_rng(seed)
    for _ in range(n_episodes):
        phase = rng.uniform(0, 2 * np.pi, state_dim)
        for t in range(length):
            state = np.sin(0.1 * t + phase).astype(np.float32)
            img = np.zeros((H_IMG, W_IMG, 3), np.uint8)
            img[:, : 1 + (t * 2) % W_IMG] = (rng.integers(0, 255, 3)).astype(np.uint8)
            frame = {
                OBS_STATE: state,
                OBS_ENV_STATE: np.cos(0.05 * t + phase[:env_dim]).astype(np.float32),
                ACTION: np.sin(0.1 * (t + 1) + phase).astype(np.float32),
                "task": "tiny task",
            }
            if with_images:
                frame[IMG] = img
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return ds


@pytest.fixture(scope="session")
def tiny_dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    make_tiny_dataset(root)
    return root


def features(state_dim=14, image=(3, H_IMG, W_IMG), env_dim=None):
    inputs = {OBS_STATE: PolicyFeature(FeatureType.STATE, (state_dim,))}
    if image:
        inputs[IMG] = PolicyFeature(FeatureType.VISUAL, image)
    if env_dim:
        inputs[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (env_dim,))
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (state_dim,))}


def small_config(state_dim=14, image=(3, H_IMG, W_IMG), env_dim=None, **overrides) -> ViperConfig:
    """A Viper config small enough for CPU tests (paper structure, tiny sizes)."""
    inputs, outputs = features(state_dim, image, env_dim)
    kw = dict(horizon=8, proprio_history=10, image_history_frames=3, image_history_stride=3,
              image_target_steps=(4, 8), dim_model=32, n_heads=4, dim_feedforward=64, n_layers=2,
              joint_embed_dim=8, dropout=0.0, device="cpu")
    kw.update(overrides)
    return ViperConfig(input_features=inputs, output_features=outputs, **kw)


def random_training_batch(cfg: ViperConfig, batch_size=2, generator=None) -> dict[str, torch.Tensor]:
    g = generator or torch.Generator().manual_seed(0)
    s = cfg.robot_state_feature.shape[0]
    w = len(cfg.state_observation_delta_indices)
    batch = {
        OBS_STATE: torch.randn(batch_size, w, s, generator=g),
        f"{OBS_STATE}_is_pad": torch.zeros(batch_size, w, dtype=torch.bool),
        ACTION: torch.randn(batch_size, cfg.horizon, cfg.action_feature.shape[0], generator=g),
        f"{ACTION}_is_pad": torch.zeros(batch_size, cfg.horizon, dtype=torch.bool),
    }
    for key, ft in cfg.image_features.items():
        t = len(cfg.image_observation_delta_indices)
        batch[key] = torch.randn(batch_size, t, *ft.shape, generator=g)
        batch[f"{key}_is_pad"] = torch.zeros(batch_size, t, dtype=torch.bool)
    if cfg.env_state_feature is not None:
        e = cfg.env_state_feature.shape[0]
        batch[OBS_ENV_STATE] = torch.randn(batch_size, w, e, generator=g)
        batch[f"{OBS_ENV_STATE}_is_pad"] = torch.zeros(batch_size, w, dtype=torch.bool)
    return batch

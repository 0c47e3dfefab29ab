"""Viper inside real LeRobot: plugin discovery, data windows, lerobot-train, checkpoints."""

import dataclasses
import json
import sys

import pytest
import torch
from helpers import BIN, IMG, make_tiny_dataset, run, small_cli_flags, small_config
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.processor_viper import make_viper_pre_post_processors

# ------------------------------------------------------------------------------ discovery
@pytest.mark.slow
def test_plugin_discovery_in_a_fresh_interpreter():
    code = """
from lerobot.configs.policies import PreTrainedConfig
assert "viper" not in PreTrainedConfig.get_known_choices()
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
assert "viper" in PreTrainedConfig.get_known_choices()
from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
cls = get_policy_class("viper")
assert cls.__name__ == "ViperPolicy" and cls.name == "viper"
from lerobot.configs.types import FeatureType, PolicyFeature
cfg = make_policy_config("viper", device="cpu",
    input_features={"observation.state": PolicyFeature(FeatureType.STATE, (14,)),
                    "observation.environment_state": PolicyFeature(FeatureType.ENV, (7,))},
    output_features={"action": PolicyFeature(FeatureType.ACTION, (14,))})
pre, post = make_pre_post_processors(cfg)
print("OK", type(cfg).__name__, type(pre).__name__, len(pre.steps), len(post.steps))
"""
    out = run([sys.executable, "-c", code]).stdout
    assert "OK ViperConfig DataProcessorPipeline 4 2" in out


# ------------------------------------------------------------------------------ data windows
@pytest.mark.parametrize("with_images", [True, False])
def test_lerobots_resolver_gives_viper_per_modality_windows(tmp_path, tiny_dataset_root, with_images):
    """LeRobot's own resolver, unpatched: the dense proprio window for the state, the sparse
    exteroceptive window for the camera or (state-only datasets) the environment state."""
    root = tiny_dataset_root
    if not with_images:
        root = tmp_path / "state_only"
        make_tiny_dataset(root, n_episodes=1, with_images=False)
    cfg = small_config(env_dim=None if with_images else 7, image=(3, 64, 96) if with_images else None)
    meta = LeRobotDataset(repo_id="local/tiny", root=root).meta
    delta = resolve_delta_timestamps(cfg, meta)
    assert getattr(resolve_delta_timestamps, "__module__", "") == "lerobot.datasets.factory"
    fps = meta.fps
    extero = IMG if with_images else OBS_ENV_STATE
    assert [round(t * fps) for t in delta[extero]] == cfg.extero_delta_indices
    assert len(cfg.extero_delta_indices) == cfg.image_history_frames + len(cfg.image_target_steps)
    assert [round(t * fps) for t in delta[OBS_STATE]] == cfg.state_observation_delta_indices
    assert [round(t * fps) for t in delta[ACTION]] == cfg.action_delta_indices
    assert cfg.delta_timestamps(meta) == delta


def test_a_window_not_built_from_the_policys_indices_is_refused(tiny_dataset_root):
    policy = ViperPolicy(small_config())
    meta = LeRobotDataset(repo_id="local/tiny", root=tiny_dataset_root).meta
    dense = {k: [i / meta.fps for i in policy.config.state_observation_delta_indices] for k in (IMG, OBS_STATE)}
    dense[ACTION] = [i / meta.fps for i in policy.config.action_delta_indices]
    ds = LeRobotDataset(repo_id="local/tiny", root=tiny_dataset_root, delta_timestamps=dense)
    pre, _ = make_viper_pre_post_processors(policy.config, meta.stats)
    batch = pre(torch.utils.data.default_collate([ds[5]]))
    with pytest.raises(ValueError, match=r"exteroceptive window of 5 frames .* got 18"):
        policy.forward(batch)


@pytest.mark.parametrize("t", [0, 4, 25])
def test_history_padding_identical_in_training_and_inference(tiny_dataset_root, t):
    """The dataset's window at frame t and the policy's own histories after t+1 steps agree."""
    torch.manual_seed(0)
    policy = ViperPolicy(small_config()).eval()
    cfg = policy.config
    meta = LeRobotDataset(repo_id="local/tiny", root=tiny_dataset_root).meta
    pre, _ = make_viper_pre_post_processors(cfg, meta.stats)
    windowed = LeRobotDataset(repo_id="local/tiny", root=tiny_dataset_root,
                              delta_timestamps=resolve_delta_timestamps(cfg, meta))
    frames = LeRobotDataset(repo_id="local/tiny", root=tiny_dataset_root)

    train_batch = pre(torch.utils.data.default_collate([windowed[t]]))
    hist, extero, _, _ = policy.training_inputs(train_batch)
    with torch.no_grad():
        trained_view = policy.model(hist, extero)["action"]

    policy.reset()
    for i in range(t + 1):
        item = frames[i]
        obs = pre({OBS_STATE: item[OBS_STATE], IMG: item[IMG]})
        chunk = policy.predict_action_chunk(obs)
    torch.testing.assert_close(chunk, trained_view, rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------ checkpoints
def test_exact_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    policy = ViperPolicy(small_config(env_dim=7)).eval()
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ViperPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.pretrained_path == tmp_path / "ckpt"  # LeRobot records where it loaded from
    assert dataclasses.replace(loaded.config, pretrained_path=None) == policy.config
    for (k1, v1), (k2, v2) in zip(policy.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert k1 == k2 and torch.equal(v1, v2), k1
    obs = {OBS_STATE: torch.randn(1, 14), IMG: torch.randn(1, *policy.config.image_features[IMG].shape)}
    torch.testing.assert_close(policy.select_action(obs), loaded.select_action(obs), rtol=0, atol=0)


def test_checkpoint_not_matching_config_is_rejected(tmp_path):
    torch.manual_seed(0)
    ViperPolicy(small_config()).save_pretrained(tmp_path / "ckpt")
    cfg_file = tmp_path / "ckpt" / "config.json"
    cfg = json.loads(cfg_file.read_text())
    cfg["n_layers"] = 3
    cfg_file.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"does not match its config.*missing=\['model.layers.2"):
        ViperPolicy.from_pretrained(tmp_path / "ckpt")
    cfg["n_layers"], cfg["dim_feedforward"] = 2, 128
    cfg_file.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="shape_mismatch=.*linear1.weight"):
        ViperPolicy.from_pretrained(tmp_path / "ckpt")


def test_corrupt_checkpoint_is_rejected(tmp_path):
    ViperPolicy(small_config()).save_pretrained(tmp_path / "ckpt")
    weights = tmp_path / "ckpt" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(ValueError, match="Cannot read Viper weights"):
        ViperPolicy.from_pretrained(tmp_path / "ckpt")


# ------------------------------------------------------------------------------ lerobot-train
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["image", "image_2_windows", "env_state"])
def test_lerobot_train_cli_writes_a_checkpoint_that_loads_and_acts(tmp_path, tiny_dataset_root, mode):
    root = tiny_dataset_root
    if mode == "env_state":  # a dataset with no camera: the environment state is the exteroception
        root = tmp_path / "state_only"
        make_tiny_dataset(root, n_episodes=2, with_images=False)
    out = tmp_path / "train"
    run([BIN / "lerobot-train", "--dataset.repo_id=local/tiny", f"--dataset.root={root}",
         "--policy.type=viper", *small_cli_flags({"windows_per_sample": 2} if mode == "image_2_windows" else None),
         "--steps=4", "--batch_size=2", "--num_workers=0",
         "--save_freq=4", "--log_freq=2", f"--output_dir={out}", "--trackio.enable=false"])
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").is_file() and (ckpt / "config.json").is_file()

    policy = ViperPolicy.from_pretrained(ckpt)
    assert policy.config.uses_images == mode.startswith("image")
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))  # as lerobot-eval does
    frames = LeRobotDataset(repo_id="local/tiny", root=root)
    policy.reset()
    for i in range(3):
        item = frames[i]
        obs = {k: item[k] for k in policy.config.input_features}
        action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 14) and torch.isfinite(action).all()

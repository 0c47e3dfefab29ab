"""`windows_per_sample`: g training windows per dataset sample, each distinct camera frame encoded once."""

import pytest
import torch
from helpers import small_config
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_policy_viper.modeling_viper import ViperPolicy


def episode(cfg, length=60, seed=0) -> dict[str, torch.Tensor]:
    """One random episode: every feature of `cfg` at `length` steps."""
    g = torch.Generator().manual_seed(seed)
    ep = {OBS_STATE: torch.randn(length, cfg.robot_state_feature.shape[0], generator=g),
          ACTION: torch.randn(length, cfg.action_feature.shape[0], generator=g)}
    for key, ft in cfg.image_features.items():
        ep[key] = torch.randn(length, *ft.shape, generator=g)
    if cfg.env_state_feature is not None:
        ep[OBS_ENV_STATE] = torch.randn(length, cfg.env_state_feature.shape[0], generator=g)
    return ep


def sample(cfg, ep: dict, t: int) -> dict[str, torch.Tensor]:
    """What LeRobotDataset gives for anchor t with cfg's delta indices: indices clamped to the
    episode, `<key>_is_pad` where they fall outside (a batch of one)."""
    length = len(ep[ACTION])
    deltas = {ACTION: cfg.action_delta_indices, OBS_STATE: cfg.state_observation_delta_indices,
              OBS_ENV_STATE: cfg.observation_delta_indices}
    out = {}
    for key, values in ep.items():
        idx = torch.tensor([t + d for d in deltas.get(key, cfg.extero_delta_indices)])
        out[key] = values[idx.clamp(0, length - 1)][None]
        out[f"{key}_is_pad"] = ((idx < 0) | (idx >= length))[None]
    return out


def cat(batches: list[dict]) -> dict:
    return {k: torch.cat([b[k] for b in batches]) for k in batches[0]}


def policy_for(g: int, seed=0, **kw) -> ViperPolicy:
    torch.manual_seed(seed)
    return ViperPolicy(small_config(windows_per_sample=g, **kw))


@pytest.mark.parametrize("inputs", ["camera", "env_state"])
@pytest.mark.parametrize("t", [0, 9, 57])  # episode start (padded history), middle, end (windows 2, 3 past it)
def test_a_sample_of_g_windows_equals_g_samples_of_one(inputs, t):
    """Window j of a g-window sample at t is exactly the one-window sample at t + j * stride:
    same inputs, references and masks (GroupNorm: features independent of the batch)."""
    kw = dict(backbone_norm="group_norm") if inputs == "camera" else dict(image=None, env_dim=6)
    multi, single = policy_for(3, **kw), policy_for(1, **kw)
    single.load_state_dict(multi.state_dict())
    ep = episode(multi.config)
    stride = multi.config.image_history_stride
    got = multi.training_inputs(sample(multi.config, ep, t))
    want = single.training_inputs(cat([sample(single.config, ep, t + j * stride) for j in range(3)]))
    close = dict(atol=1e-4, rtol=1e-4)  # convolutions over different batch sizes round differently
    for a, b in zip(got[:2], want[:2], strict=True):
        torch.testing.assert_close(a, b, **close)
    for part in (2, 3):  # ref, valid
        assert got[part].keys() == want[part].keys()
        for key in got[part]:
            # Entries past the episode's end are masked; compare where valid.
            mask = want[3][key]
            torch.testing.assert_close(got[part][key][mask], want[part][key][mask], **close)
            assert torch.equal(got[3][key], mask)


def test_each_distinct_frame_goes_through_the_backbone_once():
    """The history pass sees each distinct history frame of the sample once, the target pass
    only the target frames that are no history frame (1 and 4 windows, the small config)."""
    calls = []
    for g in (1, 4):
        policy = policy_for(g, backbone_norm="group_norm")
        policy.train()
        handle = policy.model.backbone.register_forward_hook(lambda m, i, o: calls.append((g, i[0].shape[0])))
        batch = sample(policy.config, episode(policy.config), 20)
        policy.forward(batch)
        handle.remove()
        cfg = policy.config
        hist = {o + s for o in cfg.image_history_offsets for s in cfg.window_shifts}
        targets = {k + s for k in cfg.image_target_steps for s in cfg.window_shifts}
        assert [n for gg, n in calls if gg == g] == [len(hist), len(targets - hist)]
    assert len(policy.config.extero_delta_indices) == len(hist | targets)


def test_a_shared_target_is_the_detached_history_feature():
    """A frame that is a history frame of one window and the target of an earlier one: its target
    equals its (layer-normalised) history feature and carries no gradient."""
    # Targets at the stride (3) and twice it: window 0's first target is window 1's newest frame.
    policy = policy_for(2, backbone_norm="group_norm", image_target_steps=(3, 6))
    batch = sample(policy.config, episode(policy.config), 20)
    _, extero, ref, _ = policy.training_inputs(batch)
    newest_of_window_1 = extero[1, -1]  # (P, C)
    expected = torch.nn.functional.layer_norm(newest_of_window_1, newest_of_window_1.shape[-1:])
    torch.testing.assert_close(ref["extero"][0, 0], expected.detach())
    assert extero.requires_grad and not ref["extero"].requires_grad


@pytest.mark.parametrize("overrides", [dict(image_target_encoder="ema"),
                                       dict(image_target_batch_norm="running")])
def test_targets_come_from_the_target_pass_when_the_history_pass_differs(overrides):
    """With an EMA target encoder or eval-mode targets, no target takes a history feature: every
    target frame goes through the target pass."""
    policy = policy_for(2, image_target_steps=(3, 6), **overrides)
    policy.train()
    sizes = []
    encoder = policy.model.target_backbone if "image_target_encoder" in overrides else policy.model.backbone
    encoder.register_forward_hook(lambda m, i, o: sizes.append(i[0].shape[0]))
    policy.forward(sample(policy.config, episode(policy.config), 20))
    cfg = policy.config
    targets = {k + s for k in cfg.image_target_steps for s in cfg.window_shifts}
    assert sizes[-1] == len(targets)


def test_windows_per_sample_extends_the_data_windows_and_is_validated():
    cfg = small_config(windows_per_sample=3)
    s = cfg.image_history_stride
    assert cfg.window_shifts == [0, s, 2 * s]
    assert cfg.action_delta_indices == list(range(cfg.horizon + 2 * s))
    assert cfg.state_observation_delta_indices[-1] == cfg.horizon + 2 * s
    assert cfg.extero_delta_indices == sorted(set(cfg.extero_delta_indices))
    assert small_config().extero_delta_indices == small_config().image_history_offsets + list(
        small_config().image_target_steps)
    with pytest.raises(ValueError, match="windows_per_sample.*0"):
        small_config(windows_per_sample=0)
    policy = ViperPolicy(small_config(windows_per_sample=2))
    one_window = sample(small_config(), episode(policy.config), 20)
    with pytest.raises(ValueError, match="window has"):
        policy.training_inputs(one_window)


@pytest.mark.parametrize("t", [3, 30])  # 40-frame episodes: windows 30, 33, 36 reach the end
def test_lerobot_dataset_windows_unfold_into_the_one_window_samples(tiny_dataset_root, t):
    """Through a real LeRobotDataset and the policy's processors: the g-window sample at frame t
    unfolds into exactly the one-window samples at t, t + s, t + 2s of the same episode."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_viper.processor_viper import make_viper_pre_post_processors

    multi, single = policy_for(3, backbone_norm="group_norm"), policy_for(1, backbone_norm="group_norm")
    single.load_state_dict(multi.state_dict())
    meta = LeRobotDataset(repo_id="local/tiny", root=tiny_dataset_root).meta
    pre, _ = make_viper_pre_post_processors(multi.config, meta.stats)

    def batch(cfg, anchors):
        ds = LeRobotDataset(repo_id="local/tiny", root=tiny_dataset_root, delta_timestamps=cfg.delta_timestamps(meta))
        return pre(torch.utils.data.default_collate([ds[a] for a in anchors]))

    s = multi.config.image_history_stride
    anchors = [a for a in (t, t + s, t + 2 * s) if a < 40]  # LeRobot samples anchors inside the episode
    got = multi.training_inputs(batch(multi.config, [t]))
    want = single.training_inputs(batch(single.config, anchors))
    close = dict(atol=1e-4, rtol=1e-4)
    k = len(anchors)
    for a, b in zip(got[:2], want[:2], strict=True):
        torch.testing.assert_close(a[:k], b, **close)
    for key, mask in want[3].items():
        assert torch.equal(got[3][key][:k], mask)
        torch.testing.assert_close(got[2][key][:k][mask], want[2][key][mask], **close)
        assert not got[3][key][k:].any()  # windows anchored past the episode's end train nothing

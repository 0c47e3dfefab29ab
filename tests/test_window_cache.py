"""The in-memory window cache returns exactly what LeRobot 0.6.1's reader returns."""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_policy_viper import compat_lerobot, window_cache
from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.testing import TOP_CAMERA, make_synthetic_dataset


def viper_windows(ds_meta, image_size=(32, 48)):
    inputs = {OBS_STATE: PolicyFeature(FeatureType.STATE, (14,)), OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (7,))}
    if image_size:
        inputs[TOP_CAMERA] = PolicyFeature(FeatureType.VISUAL, (3, *image_size))
    cfg = ViperConfig(input_features=inputs, output_features={ACTION: PolicyFeature(FeatureType.ACTION, (14,))},
                      device="cpu", horizon=10, proprio_history=10, image_history_frames=3, image_history_stride=4,
                      image_target_steps=(5, 10), n_action_steps=1)
    return compat_lerobot.resolve_delta_timestamps(cfg, ds_meta)


def all_items(root, delta, episodes=None):
    ds = LeRobotDataset(repo_id="local/synthetic", root=root, delta_timestamps=delta, episodes=episodes)
    return [ds[i] for i in range(len(ds))]


def assert_same(cached, lerobots):
    assert len(cached) == len(lerobots)
    for i, (a, b) in enumerate(zip(cached, lerobots, strict=True)):
        assert a.keys() == b.keys(), i
        for key in a:
            if isinstance(a[key], torch.Tensor):
                assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), (i, key)
            else:
                assert a[key] == b[key], (i, key)


@pytest.fixture
def lerobot_reader():
    """Run the body with LeRobot's own reader, then put the cache back."""
    window_cache.uninstall()
    yield
    with pytest.MonkeyPatch.context() as m:
        m.delenv(window_cache.ENV_SWITCH, raising=False)
        assert window_cache.install()


def _compare(root, delta, episodes=None):
    assert getattr(DatasetReader._query_hf_dataset, "_viper_window_cache", False), "cache not installed by the plugin"
    cached = all_items(root, delta, episodes)
    window_cache.uninstall()
    try:
        assert not getattr(DatasetReader._query_hf_dataset, "_viper_window_cache", False)
        reference = all_items(root, delta, episodes)
    finally:
        window_cache.install()
    assert_same(cached, reference)


@pytest.mark.parametrize("episodes", [None, [0, 2]])
def test_state_windows_identical_to_lerobot(tmp_path, episodes):
    meta = make_synthetic_dataset(tmp_path / "ds", n_episodes=3, length=30, image_size=None).meta
    _compare(tmp_path / "ds", viper_windows(meta, image_size=None), episodes)


def test_video_windows_identical_to_lerobot(tmp_path):
    """Video keys: the frames decoded at the cached timestamps equal LeRobot's."""
    meta = make_synthetic_dataset(tmp_path / "ds", n_episodes=2, length=20, image_size=(32, 48), use_videos=True).meta
    _compare(tmp_path / "ds", viper_windows(meta), episodes=[1])


def test_png_images_keep_lerobots_path(tmp_path):
    meta = make_synthetic_dataset(tmp_path / "ds", n_episodes=2, length=15, image_size=(32, 48)).meta
    ds = LeRobotDataset(repo_id="local/synthetic", root=tmp_path / "ds", delta_timestamps=viper_windows(meta))
    ds[3]
    cache = window_cache.columns_of(ds.reader)
    assert cache.column(TOP_CAMERA) is None and cache.column(OBS_STATE) is not None
    _compare(tmp_path / "ds", viper_windows(meta))


def test_cache_follows_a_replaced_hf_dataset(tmp_path):
    meta = make_synthetic_dataset(tmp_path / "ds", n_episodes=2, length=15, image_size=None).meta
    ds = LeRobotDataset(repo_id="local/synthetic", root=tmp_path / "ds", delta_timestamps=viper_windows(meta, None))
    first = window_cache.columns_of(ds.reader)
    assert window_cache.columns_of(ds.reader) is first
    ds.reader.load_and_activate()
    assert window_cache.columns_of(ds.reader) is not first


def test_large_columns_are_not_cached(tmp_path, monkeypatch):
    meta = make_synthetic_dataset(tmp_path / "ds", n_episodes=1, length=10, image_size=None).meta
    ds = LeRobotDataset(repo_id="local/synthetic", root=tmp_path / "ds", delta_timestamps=viper_windows(meta, None))
    monkeypatch.setattr(window_cache, "MAX_COLUMN_BYTES", 10 * 14 * 4 - 1)  # one byte short of the state column
    cache = window_cache.columns_of(ds.reader)
    assert cache.column(OBS_STATE) is None and cache.column(OBS_ENV_STATE) is not None
    _compare(tmp_path / "ds", viper_windows(meta, None))  # the state window through LeRobot's path


def test_version_gate_and_switch(monkeypatch, lerobot_reader):
    assert not window_cache.install("0.7.0")
    assert not window_cache.needs_patch("1.0.0") and window_cache.needs_patch("0.6.1")
    monkeypatch.setenv(window_cache.ENV_SWITCH, "0")
    assert not window_cache.install("0.6.1")
    assert not getattr(DatasetReader._query_hf_dataset, "_viper_window_cache", False)

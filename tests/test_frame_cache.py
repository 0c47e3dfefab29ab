"""The frame cache returns exactly what LeRobot's own video decoder returns, decodes each episode
once, rebuilds what a changed dataset invalidates, and installs only over the per-item decoding
it implements."""

import os
import pickle

import pytest
import torch
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_policy_viper import frame_cache
from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.testing import TOP_CAMERA, make_synthetic_dataset


def viper_windows(ds_meta, image_size=(32, 48)):
    """A small Viper's per-modality windows, from LeRobot's own resolver."""
    inputs = {OBS_STATE: PolicyFeature(FeatureType.STATE, (14,)), OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (7,)),
              TOP_CAMERA: PolicyFeature(FeatureType.VISUAL, (3, *image_size))}
    cfg = ViperConfig(input_features=inputs, output_features={ACTION: PolicyFeature(FeatureType.ACTION, (14,))},
                      device="cpu", horizon=10, proprio_history=10, image_history_frames=3, image_history_stride=4,
                      image_target_steps=(5, 10), n_action_steps=1)
    return resolve_delta_timestamps(cfg, ds_meta)


def assert_same(cached, lerobots):
    assert len(cached) == len(lerobots)
    for i, (a, b) in enumerate(zip(cached, lerobots, strict=True)):
        assert a.keys() == b.keys(), i
        for key in a:
            if isinstance(a[key], torch.Tensor):
                assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), (i, key)
            else:
                assert a[key] == b[key], (i, key)


def _items(root, delta, episodes=None):
    """Every item one at a time, then a shuffled batch as a DataLoader asks for it (`__getitems__`)."""
    ds = LeRobotDataset(repo_id="local/synthetic", root=root, delta_timestamps=delta, episodes=episodes)
    order = torch.randperm(len(ds), generator=torch.Generator().manual_seed(0)).tolist()
    return ds, [ds[i] for i in range(len(ds))] + ds.__getitems__(order[:20])


@pytest.fixture(autouse=True)
def cache_folder(tmp_path, monkeypatch):
    """Every test's frame files in its own folder (the user's cache folder otherwise)."""
    monkeypatch.setenv(frame_cache.ENV_DIR, str(tmp_path / "frames"))
    return tmp_path / "frames"


def _files(root):
    return sorted((frame_cache.cache_dir_for(root) / TOP_CAMERA).glob("*.u8"))


@pytest.fixture
def video_dataset(tmp_path):
    meta = make_synthetic_dataset(tmp_path / "ds", n_episodes=3, length=25, image_size=(32, 48), use_videos=True).meta
    return tmp_path / "ds", viper_windows(meta)


@pytest.fixture
def decoding_counted(monkeypatch):
    """The number of episodes the cache decodes (through LeRobot's decoder, as before)."""
    calls = []
    decode = frame_cache.decode_episode
    monkeypatch.setattr(frame_cache, "decode_episode", lambda *a: calls.append(a[1:]) or decode(*a))
    return calls


def _lerobots(root, delta, episodes=None):
    frame_cache.uninstall()
    try:
        assert not getattr(DatasetReader._query_videos, "_viper_frame_cache", False)
        return _items(root, delta, episodes)[1]
    finally:
        frame_cache.install()


@pytest.mark.parametrize("episodes", [None, [2, 0]])
def test_frames_identical_to_lerobots_decoder(video_dataset, episodes):
    root, delta = video_dataset
    assert getattr(DatasetReader._query_videos, "_viper_frame_cache", False), "not installed by the plugin"
    ds, cached = _items(root, delta, episodes)
    assert cached[0][TOP_CAMERA].dtype == torch.float32 and cached[0][TOP_CAMERA].shape == (len(delta[TOP_CAMERA]), 3, 32, 48)
    assert_same(cached, _lerobots(root, delta, episodes))
    assert len(_files(root)) == (3 if episodes is None else 2)
    assert not [p for p in root.rglob("*") if "frame" in p.name]  # nothing written into the dataset


def test_uint8_frames_identical_too(video_dataset):
    root, delta = video_dataset
    ds = LeRobotDataset(repo_id="local/synthetic", root=root, delta_timestamps=delta, return_uint8=True)
    cached = [ds[i][TOP_CAMERA] for i in (0, 30, 74)]
    frame_cache.uninstall()
    try:
        ref = LeRobotDataset(repo_id="local/synthetic", root=root, delta_timestamps=delta, return_uint8=True)
        assert all(torch.equal(a, ref[i][TOP_CAMERA]) for a, i in zip(cached, (0, 30, 74), strict=True))
    finally:
        frame_cache.install()
    assert cached[0].dtype == torch.uint8


def test_each_episode_is_decoded_once_across_readers_and_processes(video_dataset, decoding_counted):
    root, delta = video_dataset
    _items(root, delta)
    assert sorted(decoding_counted) == [(TOP_CAMERA, 0), (TOP_CAMERA, 1), (TOP_CAMERA, 2)]
    ds, _ = _items(root, delta)  # a new reader (another process would do the same) finds the files
    pickle.loads(pickle.dumps(ds))[10]  # a DataLoader worker's copy: no open files travel, none rebuilt
    assert len(decoding_counted) == 3


def test_a_changed_video_is_decoded_again_and_its_stale_file_removed(video_dataset, decoding_counted):
    root, delta = video_dataset
    ds, _ = _items(root, delta)
    video = root / ds.meta.get_video_file_path(1, TOP_CAMERA)
    before = set(_files(root))
    stat = video.stat()
    os.utime(video, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # the dataset was rewritten
    n = len(decoding_counted)
    _, again = _items(root, delta)
    assert len(decoding_counted) > n
    after = set(_files(root))
    # The episodes share one video file here (LeRobot concatenates them), so all three are rebuilt
    # and none of the stale files is left.
    assert len(after) == 3 and after.isdisjoint(before)
    assert_same(again, _lerobots(root, delta))


def test_a_failed_decode_leaves_no_file(video_dataset, monkeypatch):
    root, delta = video_dataset

    def broken(*args):
        raise RuntimeError("decoder crashed")

    monkeypatch.setattr(frame_cache, "decode_episode", broken)
    ds = LeRobotDataset(repo_id="local/synthetic", root=root, delta_timestamps=delta)
    with pytest.raises(RuntimeError, match="decoder crashed"):
        ds[0]
    assert not list(frame_cache.cache_dir_for(root).rglob("*.u8*"))


def test_a_truncated_file_is_rebuilt(video_dataset, decoding_counted):
    root, delta = video_dataset
    _items(root, delta)
    (path,) = (frame_cache.cache_dir_for(root) / TOP_CAMERA).glob("episode_000000.*.u8")
    path.write_bytes(path.read_bytes()[:100])
    n = len(decoding_counted)
    _, again = _items(root, delta)
    assert len(decoding_counted) == n + 1
    assert_same(again, _lerobots(root, delta))


def test_cache_folder_override_and_switch(video_dataset, monkeypatch, tmp_path):
    root, delta = video_dataset
    monkeypatch.delenv(frame_cache.ENV_DIR)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    _items(root, delta, episodes=[0])
    (folder,) = (tmp_path / "xdg" / "lerobot_policy_viper" / "frames").iterdir()
    assert folder.name.startswith("ds-") and list(folder.rglob("*.u8"))
    monkeypatch.setenv(frame_cache.ENV_DIR, str(tmp_path / "elsewhere"))
    _items(root, delta, episodes=[0])
    assert list((tmp_path / "elsewhere").rglob("*.u8"))
    frame_cache.uninstall()
    try:
        monkeypatch.setenv(frame_cache.ENV_SWITCH, "0")
        assert not frame_cache.install()
        monkeypatch.delenv(frame_cache.ENV_SWITCH)
    finally:
        assert frame_cache.install()


def test_behaviour_gate(monkeypatch, caplog):
    """Installed only over a `_query_videos` that decodes one item's cameras the way the cache
    implements; any other is left alone, with the reason logged."""
    assert frame_cache.unsupported_reason() is None  # the installed LeRobot's

    def batched(self, query_timestamps_per_item, ep_idxs): ...

    frame_cache.uninstall()
    try:
        monkeypatch.setattr(DatasetReader, "_query_videos", batched)
        with caplog.at_level("WARNING"):
            assert not frame_cache.install()
        assert "frame cache not installed" in caplog.text and DatasetReader._query_videos is batched
    finally:
        monkeypatch.undo()
        assert frame_cache.install()

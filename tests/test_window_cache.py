"""The in-memory window cache returns exactly what LeRobot's own (batched) reader returns, and
installs only where LeRobot's reader reads windows the way the cache implements."""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_policy_viper import window_cache
from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.testing import TOP_CAMERA, make_synthetic_dataset


def viper_windows(ds_meta, image_size=(32, 48)):
    inputs = {OBS_STATE: PolicyFeature(FeatureType.STATE, (14,)), OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (7,))}
    if image_size:
        inputs[TOP_CAMERA] = PolicyFeature(FeatureType.VISUAL, (3, *image_size))
    cfg = ViperConfig(input_features=inputs, output_features={ACTION: PolicyFeature(FeatureType.ACTION, (14,))},
                      device="cpu", horizon=10, proprio_history=10, image_history_frames=3, image_history_stride=4,
                      image_target_steps=(5, 10), n_action_steps=1)
    return resolve_delta_timestamps(cfg, ds_meta)  # LeRobot's per-modality windows


def all_items(root, delta, episodes=None):
    """Every item one at a time, then a shuffled batch with repeats the way a DataLoader asks
    (`__getitems__`: one batched read for all of them)."""
    ds = LeRobotDataset(repo_id="local/synthetic", root=root, delta_timestamps=delta, episodes=episodes)
    order = torch.randperm(len(ds), generator=torch.Generator().manual_seed(0)).tolist()
    return [ds[i] for i in range(len(ds))] + ds.__getitems__(order + order[:5])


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


def test_behaviour_gate_and_switch(monkeypatch, lerobot_reader, caplog):
    """The cache installs only over a reader whose window queries take the batched lists it
    implements; any other reader is left alone, with the reason logged."""
    assert window_cache.unsupported_reason() is None  # the installed LeRobot's batched reads

    class PerItemReader:  # LeRobot 0.6's per-item queries
        def _query_hf_dataset(self, query_indices): ...
        def _get_query_timestamps(self, current_ts, query_indices=None): ...

    assert "_query_hf_dataset" in window_cache.unsupported_reason(PerItemReader)
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", PerItemReader._query_hf_dataset)
    with caplog.at_level("WARNING"):
        assert not window_cache.install()
    assert "window cache not installed" in caplog.text
    assert DatasetReader._query_hf_dataset is PerItemReader._query_hf_dataset
    monkeypatch.undo()
    monkeypatch.setenv(window_cache.ENV_SWITCH, "0")
    assert not window_cache.install()
    assert not getattr(DatasetReader._query_hf_dataset, "_viper_window_cache", False)


def test_a_pickled_reader_installs_the_cache_where_it_is_unpickled(tmp_path, lerobot_reader):
    """What a spawned DataLoader worker does with its copy of the dataset: unpickling the reader
    runs the hook, which installs the cache in that process; the worker's copy builds its own
    columns (none travel in the pickle)."""
    import pickle

    window_cache.install()
    meta = make_synthetic_dataset(tmp_path / "ds", n_episodes=1, length=10, image_size=None).meta
    ds = LeRobotDataset(repo_id="local/synthetic", root=tmp_path / "ds", delta_timestamps=viper_windows(meta, None))
    ds[0]
    assert window_cache.columns_of(ds.reader).columns  # built in this process
    data = pickle.dumps(ds)
    window_cache.uninstall()  # as in a process that never imported the plugin
    assert not getattr(DatasetReader._query_hf_dataset, "_viper_window_cache", False)
    copy = pickle.loads(data)
    assert getattr(DatasetReader._query_hf_dataset, "_viper_window_cache", False), "unpickling did not install it"
    assert getattr(copy.reader, "_viper_window_cache", None) is None
    assert_same([copy[i] for i in range(len(copy))], [ds[i] for i in range(len(ds))])


def test_pickling_without_the_cache_is_lerobots(tmp_path, lerobot_reader):
    import pickle

    meta = make_synthetic_dataset(tmp_path / "ds", n_episodes=1, length=10, image_size=None).meta
    ds = LeRobotDataset(repo_id="local/synthetic", root=tmp_path / "ds", delta_timestamps=viper_windows(meta, None))
    assert "__getstate__" not in vars(DatasetReader)
    pickle.loads(pickle.dumps(ds))
    assert not getattr(DatasetReader._query_hf_dataset, "_viper_window_cache", False)


@pytest.mark.slow
def test_lerobot_train_workers_serve_windows_from_the_cache(tmp_path):
    """The real `lerobot-train` with the presets' two loader workers (LeRobot starts them with
    "spawn"): every worker process serves its windows from the cache, not only the main one."""
    import json

    from helpers import BIN, run, small_cli_flags

    make_synthetic_dataset(tmp_path / "ds", repo_id="local/tiny", n_episodes=2, length=40, image_size=None)
    trace = tmp_path / "trace"
    with pytest.MonkeyPatch.context() as m:
        m.setenv(window_cache.ENV_TRACE, str(trace))
        import helpers

        m.setitem(helpers.SUBPROCESS_ENV, window_cache.ENV_TRACE, str(trace))
        run([BIN / "lerobot-train", "--dataset.repo_id=local/tiny", f"--dataset.root={tmp_path / 'ds'}",
             "--policy.type=viper", *small_cli_flags(), "--steps=6", "--batch_size=4", "--num_workers=2",
             "--save_freq=6", "--log_freq=3", f"--output_dir={tmp_path / 'train'}", "--trackio.enable=false"])
    served = [json.loads(p.read_text()) for p in trace.glob("*.json")]
    workers = [s for s in served if s["process"] != "MainProcess"]
    assert len(workers) == 2, served

"""Camera frames at memory speed: every video frame decoded once per dataset, then read from a
memory-mapped file.

LeRobot 0.6.1 decodes the frames of every sample's window from the episode's video each time the
sample is drawn (`DatasetReader._query_videos`): a Viper camera sample asks for 10 frames, and
each request seeks to a keyframe and decodes forward, so an epoch decodes every frame many times
over. `install()` replaces that method, where it has the signature the cache implements, by
lookups into one uint8 file per (camera, episode), written on the episode's first use by
LeRobot's own decoder (`decode_video_frames`, the reader's backend, all of the episode's frames
at once) and memory-mapped from then on. The page cache keeps small files in memory and shares
them between DataLoader workers; large ones (480x640) are read from disk at the speed of a
memory-mapped file instead of decoded. Values equal LeRobot's decoder output bit for bit (float32
in [0, 1] as uint8 / 255, the decoder's own conversion; `tests/test_frame_cache.py` compares
whole datasets).

Files live in the user's cache folder (`~/.cache/lerobot_policy_viper/frames/<dataset>-<hash of
its path>/`, or under `LEROBOT_POLICY_VIPER_FRAME_CACHE_DIR`), never inside the dataset, whose
folder `push_to_hub` uploads. Each file is named by a fingerprint of what it was decoded from
(video file size and mtime, the episode's span in it, the frame size, the backend): a changed
dataset gets new files, and the old ones of that camera and episode are removed. A file is
written under a temporary name and renamed, so a crash never leaves a half-written one, and two
processes that build the same episode at once both write identical files. Depth videos keep
LeRobot's path. `LEROBOT_POLICY_VIPER_FRAME_CACHE=0` keeps LeRobot's decoding. Like the window
cache, it rides along with a pickled dataset into spawned DataLoader workers (`window_cache.WorkerHook` installs both).
"""

import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

ENV_SWITCH = "LEROBOT_POLICY_VIPER_FRAME_CACHE"
ENV_DIR = "LEROBOT_POLICY_VIPER_FRAME_CACHE_DIR"
FOLDER = "lerobot_policy_viper/frames"  # under the user's cache folder
_MARK = "_viper_frame_cache"


def cache_dir(reader) -> Path:
    return cache_dir_for(reader.root)


def cache_dir_for(root: str | Path) -> Path:
    """Where the frame files of the dataset at `root` live: `<LEROBOT_POLICY_VIPER_FRAME_CACHE_DIR
    or ~/.cache/lerobot_policy_viper/frames>/<dataset folder name>-<hash of its path>`. Not inside
    the dataset: `LeRobotDataset.push_to_hub` uploads what its folder holds."""
    root = Path(root).resolve()
    base = os.environ.get(ENV_DIR) or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / FOLDER
    return Path(base) / f"{root.name}-{hashlib.sha1(str(root).encode()).hexdigest()[:12]}"


def _fingerprint(reader, key: str, ep_idx: int) -> tuple[str, dict]:
    """(short hash, what it hashes) of everything an episode's frames are decoded from."""
    ep = reader._meta.episodes[ep_idx]
    video = Path(reader.root) / reader._meta.get_video_file_path(ep_idx, key)
    stat = video.stat()
    source = {"video": str(reader._meta.get_video_file_path(ep_idx, key)), "size": stat.st_size,
              "mtime_ns": stat.st_mtime_ns, "from_timestamp": float(ep[f"videos/{key}/from_timestamp"]),
              "length": int(ep["dataset_to_index"] - ep["dataset_from_index"]), "fps": reader._meta.fps,
              "shape": list(reader._meta.features[key]["shape"]), "backend": str(reader._video_backend)}
    return hashlib.sha1(json.dumps(source, sort_keys=True).encode()).hexdigest()[:16], source


def _episode_file(reader, key: str, ep_idx: int) -> tuple[Path, str, dict]:
    digest, source = _fingerprint(reader, key, ep_idx)
    folder = cache_dir(reader) / key
    return folder / f"episode_{ep_idx:06d}.{digest}.u8", digest, source


def decode_episode(reader, key: str, ep_idx: int) -> torch.Tensor:
    """Every frame of one episode's video, (T, 3, h, w) uint8, through LeRobot's decoder."""
    from lerobot.datasets.video_utils import decode_video_frames

    ep = reader._meta.episodes[ep_idx]
    start = float(ep[f"videos/{key}/from_timestamp"])
    length = int(ep["dataset_to_index"] - ep["dataset_from_index"])
    timestamps = [start + i / reader._meta.fps for i in range(length)]
    video = Path(reader.root) / reader._meta.get_video_file_path(ep_idx, key)
    return decode_video_frames(video, timestamps, reader._tolerance_s, reader._video_backend, return_uint8=True)


def _write(path: Path, frames: np.ndarray) -> None:
    """`frames` to `path` atomically (temporary file in the same folder, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(np.ascontiguousarray(frames).tobytes())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class EpisodeFrames:
    """The memory-mapped frames of (camera, episode) files of one reader, opened on first use."""

    def __init__(self, reader):
        self.reader = reader
        self.maps: dict[tuple[str, int], np.memmap] = {}

    def frames(self, key: str, ep_idx: int) -> np.memmap:
        """(T, 3, h, w) uint8 frames of the episode, decoded and written on the first call anywhere."""
        if (key, ep_idx) not in self.maps:
            path, digest, source = _episode_file(self.reader, key, ep_idx)
            h, w, c = source["shape"]
            shape = (source["length"], c, h, w)
            if not path.is_file() or path.stat().st_size != int(np.prod(shape)):
                frames = decode_episode(self.reader, key, ep_idx).numpy()
                if frames.shape != shape:
                    raise ValueError(f"{source['video']}: decoded frames of episode {ep_idx} have shape "
                                     f"{frames.shape}, the dataset's features say {shape}")
                _write(path, frames)
                for stale in path.parent.glob(f"episode_{ep_idx:06d}.*.u8"):
                    if stale != path:
                        stale.unlink(missing_ok=True)
            self.maps[key, ep_idx] = np.memmap(path, dtype=np.uint8, mode="r", shape=shape)
        return self.maps[key, ep_idx]


def frames_of(reader) -> EpisodeFrames:
    cache = getattr(reader, _MARK, None)
    if cache is None:
        cache = EpisodeFrames(reader)
        setattr(reader, _MARK, cache)
    return cache


def query_videos(original, reader, query_timestamps: dict[str, list[float]], ep_idx: int) -> dict:
    """`DatasetReader._query_videos` from the frame files; depth videos go to `original`."""
    fps = reader._meta.fps
    depth = set(reader._meta.depth_keys)
    result, rest = {}, {}
    for key, stamps in query_timestamps.items():
        if key in depth:
            rest[key] = stamps
            continue
        frames = frames_of(reader).frames(key, ep_idx)
        rows = np.asarray([round(ts * fps) for ts in stamps])  # timestamps of the episode's own frames
        if rows.min() < 0 or rows.max() >= len(frames):
            raise IndexError(f"{key}: timestamps {stamps} fall outside episode {ep_idx}'s {len(frames)} frames")
        batch = torch.from_numpy(frames[rows])
        result[key] = (batch if reader._return_uint8 else batch.to(torch.float32) / 255).squeeze(0)
    if rest:
        result.update(original(reader, rest, ep_idx))
    return result


# The method the cache replaces, with the parameters it implements (one item's windows, all cameras).
REPLACED = ("_query_videos", ("self", "query_timestamps", "ep_idx"))


def unsupported_reason(reader_cls=None) -> str | None:
    """Why the installed LeRobot's `DatasetReader` is not the one this cache implements (None if
    it is): `_query_videos` must take one item's `{camera: timestamps}` and its episode."""
    import inspect

    if reader_cls is None:
        from lerobot.datasets.dataset_reader import DatasetReader as reader_cls
    name, params = REPLACED
    method = getattr(reader_cls, name, None)
    method = getattr(method, "original", method)  # ours, installed before: check what it wraps
    if method is None:
        return f"DatasetReader.{name} does not exist"
    found = tuple(inspect.signature(method).parameters)
    if found != params:
        return f"DatasetReader.{name}{found} is not {name}{params}, the per-item decoding the cache implements"
    return None


def install() -> bool:
    """Serve LeRobot's video frames from the frame files if its `DatasetReader` decodes them the
    way the cache implements (`unsupported_reason`; otherwise it logs why and leaves LeRobot's
    decoding alone) and `LEROBOT_POLICY_VIPER_FRAME_CACHE` is not "0"; True if active."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return False
    reason = unsupported_reason()
    if reason is not None:
        logging.getLogger(__name__).warning("lerobot_policy_viper: frame cache not installed: %s", reason)
        return False
    from lerobot.datasets.dataset_reader import DatasetReader

    from .window_cache import _patched

    current = DatasetReader._query_videos
    if not getattr(current, _MARK, False):
        DatasetReader._query_videos = _patched(query_videos, current, _MARK)
    logging.debug("lerobot_policy_viper: frame cache installed")
    return True


def uninstall() -> None:
    """Restore LeRobot's own decoding (tests and benchmarks compare both paths)."""
    from lerobot.datasets.dataset_reader import DatasetReader

    current = DatasetReader._query_videos
    if getattr(current, _MARK, False):
        DatasetReader._query_videos = current.original

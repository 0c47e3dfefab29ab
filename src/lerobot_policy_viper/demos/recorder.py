"""The demonstration recorder: scripted episodes -> a finalised `LeRobotDataset` on disk.

Attempts use seeds seed, seed+1, ... in order (with several worker processes too), so a seed
gives the same dataset whatever the number of workers. Only successful replays are kept. The
dataset is written next to its destination and moved into place once finalised: an interrupted
or failed run leaves nothing at the destination, and an existing dataset is never replaced
without `overwrite=True`.
"""

import contextlib
import multiprocessing as mp
import shutil
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from gym_aloha.constants import JOINTS
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE
from tqdm import tqdm

from ..tasks.constants import CONTROL_FPS, DEFAULT_RENDER_PROFILE, RENDER_PROFILES, TOP_CAMERA
from ..tasks.env import AlohaTaskEnv
from ..tasks.recording import Recording, write_recording_info
from ..tasks.tasks import get_task
from .rollout import Episode, record_episode
from .scripted import SCRIPT_VERSIONS


@dataclass
class RecordingConfig:
    """What to record.

    `image_size=None` records joints and object poses only (no rendering). A camera recording
    (`image_size=(h, w)`) stores the top camera and the joints, and the object poses only with
    `env_state=True`: LeRobot's ACT and Diffusion Policy use `observation.environment_state`
    whenever a dataset has it, so a camera dataset without it is the one where every policy sees
    the same inputs (camera + joints).
    """

    task: str
    episodes: int
    root: Path
    repo_id: str = "local/viper_aloha"
    image_size: tuple[int, int] | None = (480, 640)
    env_state: bool | None = None  # None: True without a camera, False with one
    render_profile: str = DEFAULT_RENDER_PROFILE
    seed: int = 0
    workers: int = 1
    storage: str = "video"
    overwrite: bool = False
    max_attempts: int | None = None

    def __post_init__(self):
        get_task(self.task)  # unknown task names list the valid ones
        self.root = Path(self.root)
        if self.episodes < 1:
            raise ValueError(f"`episodes` must be >= 1, got {self.episodes}.")
        if self.render_profile not in RENDER_PROFILES:
            raise ValueError(f"Unknown render profile {self.render_profile!r}; valid: {RENDER_PROFILES}.")
        if self.storage not in ("video", "image"):
            raise ValueError(f"`storage` must be 'video' or 'image', got {self.storage!r}.")
        if self.workers < 1:
            raise ValueError(f"`workers` must be >= 1, got {self.workers}.")
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) < 8):
            raise ValueError(f"`image_size` must be (height, width) >= 8, got {self.image_size}.")
        if self.env_state is None:
            self.env_state = self.image_size is None
        if self.image_size is None and not self.env_state:
            raise ValueError("A recording without a camera (image_size=None) needs env_state=True: it would "
                             "hold no exteroceptive observation at all.")

    @property
    def attempt_limit(self) -> int:
        return self.max_attempts or 3 * self.episodes + 10


@dataclass
class RecordingSummary:
    task: str
    root: str
    kept: int
    attempts: int
    frames: int
    wall_s: float
    failed_seeds: list[int]

    @property
    def success_rate(self) -> float:
        return self.kept / self.attempts

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.wall_s


def dataset_features(task_name: str, image_size: tuple[int, int] | None, storage: str,
                     env_state: bool = True) -> dict:
    task = get_task(task_name)
    features = {
        OBS_STATE: {"dtype": "float32", "shape": (14,), "names": list(JOINTS)},
        ACTION: {"dtype": "float32", "shape": (14,), "names": list(JOINTS)},
    }
    if env_state:
        features[OBS_ENV_STATE] = {"dtype": "float32", "shape": (task.env_state_dim,), "names": None}
    if image_size is not None:
        features[f"{OBS_IMAGES}.{TOP_CAMERA}"] = {"dtype": storage, "shape": (*image_size, 3),
                                              "names": ["height", "width", "channels"]}
    return features


def _attempt(args: tuple) -> Episode:
    """One scripted attempt in a fresh environment (runs in worker processes)."""
    task, seed, image_size, profile = args
    if image_size is None:
        env = AlohaTaskEnv(task, obs_type="state")
    else:
        env = AlohaTaskEnv(task, obs_type="all", observation_height=image_size[0],
                           observation_width=image_size[1], render_profile=profile)
    try:
        return record_episode(env, seed)
    finally:
        env.close()


def _attempts(cfg: RecordingConfig) -> Iterator[Episode]:
    """Episodes for seeds seed, seed+1, ... in order; stops being consumed once enough are kept."""
    jobs = ((cfg.task, cfg.seed + i, cfg.image_size, cfg.render_profile) for i in range(cfg.attempt_limit))
    if cfg.workers == 1:
        yield from map(_attempt, jobs)
        return
    # Spawned interpreters inherit no GL context or thread pool; a worker that dies raises
    # BrokenProcessPool here instead of hanging; pending attempts are cancelled when we stop.
    pool = ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"))
    try:
        yield from pool.map(_attempt, jobs)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _add_episode(ds: LeRobotDataset, ep: Episode, description: str) -> None:
    for t in range(len(ep.actions)):
        frame = {
            OBS_STATE: ep.states[t].astype(np.float32),
            ACTION: ep.actions[t].astype(np.float32),
            "task": description,
        }
        if OBS_ENV_STATE in ds.features:
            frame[OBS_ENV_STATE] = ep.env_states[t].astype(np.float32)
        if ep.images is not None:
            frame[f"{OBS_IMAGES}.{TOP_CAMERA}"] = ep.images[t]
        ds.add_frame(frame)
    ds.save_episode()


def record_dataset(cfg: RecordingConfig, progress: bool = True, progress_file=None) -> RecordingSummary:
    """Record `cfg.episodes` successful demonstrations into a finalised dataset at `cfg.root`;
    the progress bar (unless `progress` is False) goes to `progress_file` (default: stderr)."""
    if cfg.root.exists() and not cfg.overwrite:
        raise FileExistsError(f"{cfg.root} already exists; pass overwrite=True (--overwrite) to replace it.")
    staging = cfg.root.with_name(f".{cfg.root.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)  # leftovers of an earlier interrupted run
    staging.parent.mkdir(parents=True, exist_ok=True)
    description = get_task(cfg.task).description
    start = time.perf_counter()
    kept, attempts, frames, failed = 0, 0, 0, []
    try:
        ds = LeRobotDataset.create(cfg.repo_id, fps=CONTROL_FPS, root=staging, robot_type="aloha",
                                   features=dataset_features(cfg.task, cfg.image_size, cfg.storage, cfg.env_state),
                                   use_videos=cfg.storage == "video")
        bar = tqdm(total=cfg.episodes, desc=f"recording {cfg.task}", unit="episode", disable=not progress,
                   file=progress_file)
        with contextlib.closing(_attempts(cfg)) as episodes:  # closing stops in-flight attempts
            for ep in episodes:
                attempts += 1
                if ep.success:
                    _add_episode(ds, ep, description)
                    kept += 1
                    frames += len(ep.actions)
                    bar.update(1)
                else:
                    failed.append(ep.seed)
                bar.set_postfix(attempts=attempts, success=f"{kept / attempts:.0%}")
                if kept == cfg.episodes:
                    break
        bar.close()
        if kept < cfg.episodes:
            raise RuntimeError(
                f"Only {kept} of {attempts} attempts succeeded on {cfg.task}; {cfg.episodes} were asked for "
                f"(raise max_attempts). Nothing was written to {cfg.root}.")
        ds.finalize()
        leftover = staging / "images"  # LeRobot's frame staging folder, empty once videos are encoded
        if leftover.is_dir() and not any(p.is_file() for p in leftover.rglob("*")):
            shutil.rmtree(leftover)
        summary = RecordingSummary(cfg.task, str(cfg.root), kept, attempts, frames,
                                   time.perf_counter() - start, failed)
        contract = Recording(task=cfg.task, render_profile=cfg.render_profile, image_size=cfg.image_size,
                             env_state=cfg.env_state, script_version=SCRIPT_VERSIONS[cfg.task])
        write_recording_info(staging, contract, seed=cfg.seed, episodes=cfg.episodes, storage=cfg.storage,
                             workers=cfg.workers, attempts=attempts, success_rate=summary.success_rate,
                             failed_seeds=failed)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if cfg.root.exists():  # overwrite: the old dataset goes only once the new one is complete
        shutil.rmtree(cfg.root)
    staging.rename(cfg.root)
    return summary

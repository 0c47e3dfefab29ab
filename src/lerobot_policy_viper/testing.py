"""Testing utilities (as `numpy.testing`): a synthetic LeRobotDataset made in seconds, without
the simulator: smooth joint trajectories, a top camera whose textured picture moves with time
(so video and PNG codecs do real work), and an environment state.

It ships with the package so that this project's tests and benchmarks, and the tests of code
built on the plugin, share one fixture; the real demonstrations come from `viper-record`.
"""

from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

TOP_CAMERA = f"{OBS_IMAGES}.top"


def make_synthetic_dataset(
    root: str | Path,
    repo_id: str = "local/synthetic",
    n_episodes: int = 3,
    length: int = 40,
    state_dim: int = 14,
    env_dim: int | None = 7,
    image_size: tuple[int, int] | None = (64, 96),
    use_videos: bool = False,
    fps: int = 50,
    seed: int = 0,
    cameras: dict[str, tuple[int, int]] | None = None,
    state_names: list[str] | None = None,
) -> LeRobotDataset:
    """Write and finalise a dataset at `root` (which must not exist).

    `image_size=None` omits the top camera; `cameras` ({name: (h, w)}) replaces it with cameras
    `observation.images.<name>` of any sizes; `env_dim=None` omits the environment state;
    `state_names` names the joints (as a robot's features would)."""
    cams = {TOP_CAMERA: image_size} if cameras is None and image_size is not None else {
        f"{OBS_IMAGES}.{name}": size for name, size in (cameras or {}).items()}
    features = {
        OBS_STATE: {"dtype": "float32", "shape": (state_dim,), "names": state_names},
        ACTION: {"dtype": "float32", "shape": (state_dim,), "names": state_names},
    }
    if env_dim is not None:
        features[OBS_ENV_STATE] = {"dtype": "float32", "shape": (env_dim,), "names": None}
    for key, size in cams.items():
        features[key] = {"dtype": "video" if use_videos else "image", "shape": (*size, 3),
                         "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create(repo_id, fps=fps, features=features, root=root, use_videos=use_videos)
    rng = np.random.default_rng(seed)
    for _ in range(n_episodes):
        phase = rng.uniform(0, 2 * np.pi, state_dim)
        colour = rng.uniform(0.5, 1.0, 3)
        for t in range(length):
            frame = {
                OBS_STATE: np.sin(0.1 * t + phase).astype(np.float32),
                ACTION: np.sin(0.1 * (t + 1) + phase).astype(np.float32),
                "task": "synthetic task",
            }
            if env_dim is not None:
                frame[OBS_ENV_STATE] = np.cos(0.05 * t + np.resize(phase, env_dim)).astype(np.float32)
            for key, size in cams.items():
                frame[key] = _texture(size, t, colour, rng)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return ds


def _texture(size: tuple[int, int], t: int, colour: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Moving stripes plus sensor-like noise, (h, w, 3) uint8."""
    y, x = np.mgrid[: size[0], : size[1]]
    base = 0.5 + 0.25 * np.sin(x / 7.0 + t / 5.0) + 0.25 * np.cos(y / 9.0 - t / 7.0)
    img = base[..., None] * colour * 230 + rng.integers(0, 20, (*size, 3))
    return img.clip(0, 255).astype(np.uint8)

"""Reference trajectories for the stability analysis, from the demonstrations of the same task.

The paper: "the demonstration data are weighted and length-adjusted to obtain reference
trajectories". Construction used here, for a closed-loop run starting from object poses p0:

1. neighbours: the K demonstrations whose initial object positions are nearest to p0;
2. weights: w_i = exp(-d_i^2 / (2 sigma^2)), sigma = the median neighbour distance (an adaptive
   Gaussian kernel), normalised to sum to 1;
3. length adjustment: every neighbour is resampled (linear interpolation in normalised time) to
   the weighted mean length L = round(sum_i w_i T_i);
4. reference = sum_i w_i * resampled_i, for the proprio states, the actions and the object poses.

A fixed average over all demonstrations would ignore where the objects are (the paper rejects it
for that reason); the kernel keeps the reference close to demonstrations that started like the run.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE


@dataclass
class Demonstrations:
    states: list[np.ndarray]  # each (T_i, S)
    actions: list[np.ndarray]  # each (T_i, A)
    env_states: list[np.ndarray]  # each (T_i, E)

    @classmethod
    def load(cls, root: str | Path, repo_id: str = "local/viper_aloha") -> "Demonstrations":
        # Numeric columns only: naming the video backend keeps LeRobot from probing torchcodec
        # (a multi-line traceback per load where its FFmpeg libraries are missing) for nothing.
        ds = LeRobotDataset(repo_id, root=root, video_backend="pyav")
        cols = {k: np.stack(ds.hf_dataset[k]) for k in (OBS_STATE, ACTION, OBS_ENV_STATE)}
        episodes = np.asarray(ds.hf_dataset["episode_index"])
        split = [np.nonzero(episodes == e)[0] for e in np.unique(episodes)]
        return cls(*([cols[k][idx] for idx in split] for k in (OBS_STATE, ACTION, OBS_ENV_STATE)))

    def initial_positions(self) -> np.ndarray:
        """(n_demos, 3 * n_objects) initial object positions."""
        return np.stack([positions(e[0]) for e in self.env_states])


def positions(object_qpos: np.ndarray) -> np.ndarray:
    """xyz of every object from free-joint poses (7 numbers per object)."""
    return np.asarray(object_qpos).reshape(-1, 7)[:, :3].ravel()


def resample(x: np.ndarray, length: int) -> np.ndarray:
    """Linear resampling of a (T, D) sequence to (length, D) in normalised time."""
    src = np.linspace(0.0, 1.0, len(x))
    dst = np.linspace(0.0, 1.0, length)
    return np.stack([np.interp(dst, src, x[:, d]) for d in range(x.shape[1])], axis=1)


@dataclass
class Reference:
    states: np.ndarray  # (L, S) raw units
    actions: np.ndarray  # (L, A)
    env_states: np.ndarray  # (L, E)
    neighbours: list[int]
    weights: list[float]

    def window(self, key: str, start: int, length: int) -> np.ndarray:
        """Rows start..start+length-1, holding the last row past the end (as the dataset pads)."""
        seq = getattr(self, key)
        idx = np.clip(np.arange(start, start + length), 0, len(seq) - 1)
        return seq[idx]


def build_reference(demos: Demonstrations, initial_object_qpos: np.ndarray, k: int = 5) -> Reference:
    if not demos.states:
        raise ValueError("No demonstrations to build a reference from.")
    d = np.linalg.norm(demos.initial_positions() - positions(initial_object_qpos), axis=1)
    nearest = np.argsort(d)[: min(k, len(d))]
    sigma = max(float(np.median(d[nearest])), 1e-6)
    w = np.exp(-(d[nearest] ** 2) / (2 * sigma**2))
    w = w / w.sum()
    length = int(round(sum(wi * len(demos.states[i]) for wi, i in zip(w, nearest, strict=True))))
    blend = {
        key: sum(wi * resample(getattr(demos, key)[i], length) for wi, i in zip(w, nearest, strict=True))
        for key in ("states", "actions", "env_states")
    }
    return Reference(**blend, neighbours=[int(i) for i in nearest], weights=[float(x) for x in w])

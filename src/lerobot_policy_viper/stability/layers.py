"""Paper Fig. 4: every layer's predicted proprio trajectory for a dataset segment."""

from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from .analysis import load_viper
from .plots import plot_layer_pca


def layer_trajectories(checkpoint: str | Path, dataset: str | Path, index: int,
                       repo_id: str = "local/viper_aloha") -> tuple[np.ndarray, np.ndarray]:
    """(L, N, S) per-layer predictions of x(n+1..n+N) and the (N, S) ground truth, normalised,
    for the dataset frame `index` (its window as in training)."""
    policy, pre, _ = load_viper(checkpoint)
    meta = LeRobotDataset(repo_id, root=dataset).meta
    if not 0 <= index < meta.total_frames:
        raise ValueError(f"Frame index {index} is outside the dataset (0..{meta.total_frames - 1}).")
    ds = LeRobotDataset(repo_id, root=dataset, delta_timestamps=resolve_delta_timestamps(policy.config, meta))
    batch = pre(torch.utils.data.default_collate([ds[index]]))
    with torch.no_grad():
        hist, extero, ref, _ = policy.training_inputs(batch)
        out = policy.model(hist, extero, return_layers=True)
    if "state_layers" not in out:
        raise ValueError("This checkpoint predicts no states (predict_states=False): nothing to plot.")
    return out["state_layers"][:, 0].numpy(), ref["state"][0].numpy()


def layer_pca_figure(checkpoint, dataset, index: int, path: str | Path) -> Path:
    layers, truth = layer_trajectories(checkpoint, dataset, index)
    return plot_layer_pca(layers, truth, path)

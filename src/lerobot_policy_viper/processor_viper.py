"""Pre/post-processing pipelines of the Viper policy, built from LeRobot's processor steps."""

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_viper import ViperConfig


def make_viper_pre_post_processors(
    config: ViperConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> add batch dim -> device -> normalise (MEAN_STD for state, environment state,
    cameras and actions) on the way in; unnormalise -> CPU on the way out.

    The same normalisation applies to every step of a data window, so the history and the
    future references share one scale, and inference sees exactly the training statistics.
    """
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)

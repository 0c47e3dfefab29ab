"""The policies and inputs the speed benchmarks time (`benchmarks/profile_policy.py`,
`benchmarks/bench_inference.py`, `benchmarks/bench_policy.py`, `benchmarks/bench_camera_step.py`), in one module instead of scripts
importing each other: the presets (image size, batch, CPU sizes from `bench.sizes`), the variants
(kernel, precision and token options), the policies built from them, and random batches and
observations of the right shapes."""

import argparse

import torch
from torch import nn
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from ..configuration_viper import ViperConfig
from ..modeling_viper import ViperPolicy
from ..testing import TOP_CAMERA
from . import sizes

SMALL, SMALL_ACT = sizes.VIPER, sizes.ACT  # the CPU sizes viper-bench trains (bench.sizes)
# name -> (image (h, w) or None for the state track, batch, Viper overrides, ACT overrides); the CPU presets
# are configs/viper_cpu_state.json / viper_cpu_pixels.json and the ACT configs the benchmarks train beside them.
PRESETS = {
    "state": (None, 32, SMALL, SMALL_ACT),
    "camera": ((96, 128), 16, SMALL, SMALL_ACT),
    "paper": ((480, 640), 2, {}, {}),
}
VARIANTS = ("fp32", "nchw", "channels_last", "bf16", "compile", "frozen_stem", "token_pool2", "mha_fastpath",
            "torch_dropout")
VIPER_ONLY = ("nchw", "frozen_stem", "token_pool2", "mha_fastpath", "torch_dropout")
IMAGE_ONLY = ("nchw", "channels_last", "frozen_stem", "token_pool2")  # nothing to vary without images
ENV_DIM = 7


def features(image):
    inputs = {OBS_STATE: PolicyFeature(FeatureType.STATE, (14,))}
    if image is None:
        inputs[OBS_ENV_STATE] = PolicyFeature(FeatureType.ENV, (ENV_DIM,))
    else:
        inputs[TOP_CAMERA] = PolicyFeature(FeatureType.VISUAL, (3, *image))
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (14,))}


def variant_type(text: str) -> str:
    """argparse type of --variants: one of VARIANTS, or several joined by "+"."""
    unknown = [part for part in text.split("+") if part not in VARIANTS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown variant {unknown[0]!r} in {text!r}; valid: {VARIANTS}, joined by '+'")
    return text


def variant_for(kind: str, image, variant: str) -> str | None:
    """The variant as `kind` runs it: without the parts that do not apply to it (Viper-only
    parts for ACT, image parts for the state track); None if nothing of it applies."""
    parts = [p for p in variant.split("+") if not (image is None and p in IMAGE_ONLY)
             and not (kind == "act" and p in VIPER_ONLY)]
    return "+".join(parts) if parts else None


def make(kind, image, overrides, variant="fp32", device="cpu"):
    """A Viper or ACT policy of the preset's inputs on `device`, with the variant's options applied."""
    inputs, outputs = features(image)
    parts = variant.split("+")
    if kind == "viper":
        cfg = ViperConfig(input_features=inputs, output_features=outputs, device=device, **overrides)
        if "frozen_stem" in parts:  # what pretrained weights select (refused without them: set after validation)
            cfg.freeze_backbone_stem, cfg.backbone_norm = True, "frozen_batch_norm"
        if "token_pool2" in parts:
            cfg.image_token_pool = 2
        cfg.backbone_channels_last = "nchw" not in parts
        policy = ViperPolicy(cfg)
        if "torch_dropout" in parts:  # PyTorch's own layer (Bernoulli masks), the code before transformer.py
            for i, layer in enumerate(policy.model.layers):
                policy.model.layers[i] = torch_layer(layer)
        return policy.to(device)
    return ACTPolicy(ACTConfig(input_features=inputs, output_features=outputs, device=device,
                               **{"pretrained_backbone_weights": None, **overrides})).to(device)


def torch_layer(layer: nn.TransformerEncoderLayer) -> nn.TransformerEncoderLayer:
    """`nn.TransformerEncoderLayer` of `layer`'s sizes and weights."""
    attn = layer.self_attn
    ref = nn.TransformerEncoderLayer(attn.embed_dim, attn.num_heads, layer.linear1.out_features, layer.dropout.p,
                                     activation=layer.activation, batch_first=True, norm_first=layer.norm_first)
    ref.load_state_dict(layer.state_dict())
    return ref


def observation(image, generator) -> dict:
    """One random batch-1 observation: joints and the camera frame, or the environment state."""
    obs = {OBS_STATE: torch.randn(1, 14, generator=generator)}
    if image is None:
        obs[OBS_ENV_STATE] = torch.randn(1, ENV_DIM, generator=generator)
    else:
        obs[TOP_CAMERA] = torch.rand(1, 3, *image, generator=generator)
    return obs


def train_batch(policy, batch_size, image, device="cpu"):
    cfg, g = policy.config, torch.Generator().manual_seed(0)
    if cfg.type == "viper":
        t_state, t_img, n_act = len(cfg.state_observation_delta_indices), len(cfg.extero_delta_indices), len(cfg.action_delta_indices)
    else:
        t_state, t_img, n_act = None, None, cfg.chunk_size
    def window(t, *shape):
        return torch.randn(batch_size, *((t,) if t else ()), *shape, generator=g)
    batch = {OBS_STATE: window(t_state, 14), TOP_CAMERA: window(t_img, 3, *image), ACTION: window(n_act, 14),
             f"{ACTION}_is_pad": torch.zeros(batch_size, n_act, dtype=torch.bool)}
    if t_state:
        batch[f"{OBS_STATE}_is_pad"] = torch.zeros(batch_size, t_state, dtype=torch.bool)
        batch[f"{TOP_CAMERA}_is_pad"] = torch.zeros(batch_size, t_img, dtype=torch.bool)
    return {key: value.to(device) for key, value in batch.items()}

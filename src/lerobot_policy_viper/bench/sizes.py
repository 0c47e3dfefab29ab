"""How big each policy is when it trains on a small CPU: the one definition of the CPU sizes of
Viper, LeRobot's ACT and Diffusion Policy.

viper-bench, every benchmark script, the speed probe and the examples build their policies from
these dictionaries; the CPU presets `configs/viper_cpu_*.json` hold the same Viper sizes (a test
compares them). Only what differs from each policy's own defaults is here: Viper keeps the
paper's horizon, history and frames (its defaults), ACT and DP keep LeRobot's defaults for every
field not named. No pretrained backbone weights for any policy (nothing is downloaded).
"""

import json

# Viper: width 256, 4 layers (the paper's release: 512 wide, 4 layers).
VIPER = {"dim_model": 256, "n_heads": 8, "dim_feedforward": 1024, "n_layers": 4, "joint_embed_dim": 32}

# ACT: Viper's width and depth, ResNet-18 from scratch, a chunk of Viper's horizon executed whole.
ACT = {"pretrained_backbone_weights": None, "dim_model": 256, "dim_feedforward": 1024, "n_encoder_layers": 4,
       "n_decoder_layers": 1, "chunk_size": 50, "n_action_steps": 50}  # 8 heads: ACT's default

# Diffusion Policy: a smaller U-Net than LeRobot's (512, 1024, 2048), DDIM with 10 inference steps.
DP = {"pretrained_backbone_weights": None, "down_dims": (128, 256, 512), "noise_scheduler_type": "DDIM",
      "num_inference_steps": 10, "horizon": 16, "n_action_steps": 8}
DP_CAMERA = {"crop_shape": (88, 120), "use_group_norm": True}  # at 96x128 frames, GroupNorm from scratch


def flag_value(value) -> str:
    """A Python value as draccus reads it on the command line (None -> null, (1, 2) -> [1,2])."""
    if isinstance(value, tuple | list):
        return "[" + ",".join(map(str, value)) + "]"
    return json.dumps(value) if value is None or isinstance(value, bool) else str(value)


def flags(sizes: dict) -> tuple[str, ...]:
    """`sizes` as lerobot-train `--policy.<name>=<value>` flags."""
    return tuple(f"--policy.{name}={flag_value(value)}" for name, value in sizes.items())


def act_config(input_features: dict, output_features: dict, **overrides):
    """LeRobot's `ACTConfig` at the CPU size (`overrides` win)."""
    from lerobot.policies.act.configuration_act import ACTConfig

    return ACTConfig(input_features=input_features, output_features=output_features, **{**ACT, **overrides})


def dp_config(input_features: dict, output_features: dict, camera: bool = False, **overrides):
    """LeRobot's `DiffusionConfig` at the CPU size (with the camera settings if `camera`)."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    sizes = {**DP, **(DP_CAMERA if camera else {}), **overrides}
    return DiffusionConfig(input_features=input_features, output_features=output_features, **sizes)


def viper_config(input_features: dict, output_features: dict, **overrides):
    """`ViperConfig` at the CPU size (`overrides` win)."""
    from ..configuration_viper import ViperConfig

    return ViperConfig(input_features=input_features, output_features=output_features, **{**VIPER, **overrides})

"""Configuration of the Viper policy (`--policy.type=viper`).

Every default of `ViperConfig()` is the paper's setting (Viper, §III-C and §IV-A) or, where the
paper is silent, the authors' release (see the field's comment).
"""

from dataclasses import dataclass, field

import torchvision

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import (
    ConstantWithWarmupSchedulerConfig,
    CosineAnnealingWithWarmupSchedulerConfig,
    LRSchedulerConfig,
)
from lerobot.utils.constants import OBS_STATE

RESNET_BACKBONES = ("resnet18", "resnet34", "resnet50")
SCHEDULERS = ("none", "constant_with_warmup", "cosine_annealing_with_warmup")
BACKBONE_NORMS = ("frozen_batch_norm", "batch_norm", "group_norm")
IMAGE_TARGET_ENCODERS = ("online", "ema")
IMAGE_TARGET_BATCH_NORMS = ("batch", "running")
RUNTIMES = ("torch", "onnx")
PRETRAINED_BACKBONE_LR = 1e-5  # the paper's (and ACT's) learning rate for a pretrained backbone
ALOHA_STATE_SEGMENTS = (6, 1, 6, 1)  # left arm, left gripper, right arm, right gripper


@PreTrainedConfig.register_subclass("viper")
@dataclass
class ViperConfig(PreTrainedConfig):
    """Viper: an NMPC-style closed loop around a unified predictive transformer.

    At time n the model reads the last `proprio_history` proprioceptive states, exteroceptive
    tokens (camera feature maps of `image_history_frames` frames `image_history_stride` steps
    apart, or the environment state at those frames) and `horizon` action queries, and predicts
    in one pass N future proprio states, the exteroceptive features at the sparse steps
    `image_target_steps`, and N actions. The first `n_action_steps` (mu) actions are executed,
    then it re-plans.

    Args:
        horizon: prediction horizon N (future proprio states and actions per query).
        n_action_steps: mu, actions executed per query before re-planning (1 in simulation, 5 on
            the paper's real robot).
        proprio_history: number of past proprio states fed to the model (t-H+1..t); must be at
            least `horizon`, because the last N proprio output tokens predict x(n+1)..x(n+N).
        proprio_input_steps: how many of the most recent proprio states the model reads (None,
            default: all `proprio_history`). With k < H the older H - k states enter the encoder
            as zeros (its time convolution cannot reach them) and their tokens are one learned
            mask token: the positions stay (output slots for the predicted states), their
            content is gone. An ablation (1 = only the current state, as ACT reads it; the
            benchmark's attribution study), not the paper's model.
        image_history_frames: camera frames (or environment-state frames) in the history.
        image_history_stride: steps between those frames (5 frames, stride 10: t-40..t).
        image_target_steps: sparse k at which the future exteroceptive features are predicted
            and penalised (eq. 5); at most `image_history_frames` of them, each in 1..N. Empty
            disables the exteroceptive prediction.
        windows_per_sample: training windows g per dataset sample, `image_history_stride` steps
            apart (anchors t, t+s, .., t+(g-1)s). 1 (default, the paper): every sample is one
            window at an independently drawn t. With g > 1 the dataset reads one span that covers
            the g windows (the data windows grow by (g-1)s steps), every distinct camera frame of
            the span is read and encoded once, and a frame that is a history frame of one window
            and a target of an earlier one is encoded once for both (its target is the detached
            history feature, when the targets come from the online backbone in the same BatchNorm
            mode: `image_target_encoder="online"` and, for a trained BatchNorm backbone,
            `image_target_batch_norm="batch"`). At the default frames (t-40..t, targets
            t+10..t+50) g windows encode g+4 frames with gradient and 5 without, against 5g and
            5g. `batch_size` counts samples, so one step trains batch_size x g windows from
            batch_size anchors: fewer independent anchors per step, a change to what is learnt (an
            option to ablate, `configs/README.md`), no effect on inference.
        vision_backbone: torchvision ResNet used for camera features (layer4 maps).
        pretrained_backbone_weights: torchvision weights name, e.g. "ResNet18_Weights.IMAGENET1K_V1"
            (the paper preset); None (the default) trains from scratch and needs no download.
        freeze_backbone_stem: freeze conv1, bn1 and layer1 of the backbone (as the release does).
            None (default) picks True with pretrained weights and False without; True without
            pretrained weights is refused (it would freeze random filters).
        backbone_norm: normalisation layers of the backbone: "frozen_batch_norm" (FrozenBatchNorm2d,
            the ImageNet statistics kept fixed, as ACT/DETR and the release), "batch_norm" (trained
            BatchNorm2d) or "group_norm" (GroupNorm, 16 channels per group, as LeRobot's Diffusion
            Policy from scratch). None (default) picks "frozen_batch_norm" with pretrained weights
            and "batch_norm" without. Why not GroupNorm from scratch: Viper's image term is
            self-predictive (its targets come from the backbone), and BatchNorm's batch statistics
            make every channel vary across the batch, so the targets cannot collapse to one
            constant feature map; with GroupNorm they do (`extero_target_std` collapses on random
            images), and on Transfer Cube camera data GroupNorm learnt the actions slower (the
            measurements: configs/README.md). Viper's
            BatchNorm batch is batch x history frames, not a small one.
            "frozen_batch_norm" without pretrained weights is refused (every layer would be the
            identity); "group_norm" with them too (it would discard the ImageNet statistics).
        image_token_pool: average-pool each camera's layer4 map with this kernel and stride (ceil
            mode) before it becomes tokens and image-prediction targets. 1 (default, the paper):
            one token per layer4 cell (300 per 480x640 frame); 2 divides the image tokens by about
            4, and with them the transformer's cost at high resolution (a documented,
            ablated deviation, never the paper preset's default).
        backbone_channels_last: run the backbone's convolutions and BatchNorm on NHWC kernels
            (oneDNN on CPU, cuDNN on CUDA). In training the frames go to the backbone in
            channels-last memory format and the parameters stay in the default layout (many
            frames per call; checkpoints and optimizer state unchanged). In eval mode the
            backbone's weights are held channels-last instead (`ViperPolicy.train` switches
            them; a checkpoint is always saved in the default layout): with one frame per step,
            NCHW weights would be reordered at every call. Features, loss, gradient and actions
            equal the NCHW ones up to float rounding (tested). False: NCHW throughout. Measured
            in `benchmarks/profile_policy.py` (docs/performance.md).
        dim_model: transformer width.
        n_heads: attention heads.
        dim_feedforward: MLP hidden size.
        n_layers: transformer layers (bidirectional self-attention over all tokens).
        feedforward_activation: "gelu" or "relu".
        pre_norm: LayerNorm before (True) or after (False, the release) each sub-block.
        dropout: dropout in the transformer.
        joint_embed_dim: per-joint embedding size: every proprio scalar is lifted to this size
            before the static/dynamic encodings and flattened into one token per time step.
        use_static_encoding: add a learned vector per proprio segment to the joint embedding
            ("soft constraint", static part).
        use_dynamic_encoding: residual depthwise 3x3 Conv2d over the (time x joint) grid of the
            history ("soft constraint", dynamic part).
        state_segments: lengths of the proprio segments for the static encoding (must sum to the
            state size). None picks: 14 -> (6, 1, 6, 1) (ALOHA: arm, gripper, arm, gripper);
            otherwise (d - 1, 1) (one arm and its gripper); 1 -> (1,).
        normalize_image_targets: layer-normalise each target feature vector (over channels, no
            affine) before the MSE. The targets are detached but come from the backbone being
            trained, so raw targets let it lower the image term just by shrinking all features;
            normalised targets remove that shortcut. False compares raw features (the release).
        image_target_encoder: where the camera-feature targets of eq. 5 come from: "online" (the
            backbone being trained, under no-grad; the paper) or "ema" (an exponential moving
            average of it, updated after every optimizer step, as in BYOL/DINO: the targets drift
            slowly, so the backbone cannot chase its own targets; a deviation from the paper).
        target_ema_decay: decay of the "ema" target encoder (0.99: a time constant of ~100 steps).
        image_target_batch_norm: how a trained BatchNorm backbone (`backbone_norm="batch_norm"`)
            normalises the target frames of eq. 5: "batch" (default, as before: a train-mode pass
            over the target frames alone, normalised with their own batch statistics, which also
            updates the running statistics a second time per step) or "running" (an eval-mode
            pass: the running statistics of the history frames' pass, which alone updates them,
            as the policy normalises every frame at inference). A deviation to ablate, never a
            silent default; no effect on FrozenBatchNorm2d or GroupNorm backbones.
        predict_states: predict future proprio states and image features besides the actions
            (False is Table II's "actions only" ablation).
        state_loss_weight: w1, L1 on future proprio states (release: 0.05).
        image_loss_weight: w2, MSE on future exteroceptive features (release: 0.1).
        action_loss_weight: lambda, L1 on actions (release: 1.0).
        temporal_ensemble_coeff: if set, ACT's temporal ensembling over the predicted chunks
            (for comparison only; the paper executes mu actions with no ensembling).
        runtime: what computes a plan at inference: "torch" (this package's `ViperModel`) or
            "onnx" (ONNX Runtime on the graphs `viper-export` writes beside the checkpoint:
            `encoder.onnx` for camera frames, `planner.onnx` for the plan; CPU only, needs the
            `export` extra). Training always runs PyTorch. `viper-export` writes "onnx" into the
            exported folder's config; `--policy.runtime=torch` loads the same folder in PyTorch.
        optimizer_lr: AdamW learning rate (release: 1e-5).
        optimizer_lr_backbone: backbone learning rate. None (default) picks 1e-5 with pretrained
            weights (the release) and `optimizer_lr` without (a backbone trained from scratch
            learns at the model's rate).
        optimizer_weight_decay: AdamW weight decay (release: 1e-4).
        optimizer_grad_clip_norm: gradient clipping norm used by lerobot-train.
        scheduler: learning-rate schedule, one of "none" (the release), "constant_with_warmup",
            "cosine_annealing_with_warmup".
        scheduler_warmup_steps: warm-up steps of the schedule.
    """

    # Input / output structure.
    horizon: int = 50
    n_action_steps: int = 1
    proprio_history: int = 50
    proprio_input_steps: int | None = None
    image_history_frames: int = 5
    image_history_stride: int = 10
    image_target_steps: tuple[int, ...] = (10, 20, 30, 40, 50)
    windows_per_sample: int = 1

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MEAN_STD,
            "ENV": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    # Vision backbone.
    vision_backbone: str = "resnet18"
    pretrained_backbone_weights: str | None = None
    freeze_backbone_stem: bool | None = None
    backbone_norm: str | None = None
    image_token_pool: int = 1
    backbone_channels_last: bool = True

    # Transformer.
    dim_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 2048
    n_layers: int = 7
    feedforward_activation: str = "gelu"
    pre_norm: bool = False
    dropout: float = 0.1

    # Soft constraints (static / dynamic encoding of the proprio history).
    joint_embed_dim: int = 64
    use_static_encoding: bool = True
    use_dynamic_encoding: bool = True
    state_segments: tuple[int, ...] | None = None

    # Loss J_N (eq. 7).
    predict_states: bool = True
    state_loss_weight: float = 0.05
    image_loss_weight: float = 0.1
    action_loss_weight: float = 1.0
    normalize_image_targets: bool = True
    image_target_encoder: str = "online"
    image_target_batch_norm: str = "batch"
    target_ema_decay: float = 0.99

    # Inference.
    temporal_ensemble_coeff: float | None = None
    runtime: str = "torch"

    # Training presets.
    optimizer_lr: float = 1e-5
    optimizer_lr_backbone: float | None = None
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 10.0
    scheduler: str = "none"
    scheduler_warmup_steps: int = 500

    def __post_init__(self):
        super().__post_init__()
        self.image_target_steps = tuple(self.image_target_steps)
        if self.state_segments is not None:
            self.state_segments = tuple(self.state_segments)
        for name in ("horizon", "n_action_steps", "proprio_history", "image_history_frames",
                     "image_history_stride", "dim_model", "n_heads", "dim_feedforward", "n_layers",
                     "joint_embed_dim", "image_token_pool", "windows_per_sample"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"`{name}` must be a positive integer, got {value!r}.")
        if self.n_action_steps > self.horizon:
            raise ValueError(
                f"`n_action_steps` (mu={self.n_action_steps}) must not exceed `horizon` (N={self.horizon})."
            )
        if self.proprio_input_steps is not None and not (
                isinstance(self.proprio_input_steps, int) and 1 <= self.proprio_input_steps <= self.proprio_history):
            raise ValueError(f"`proprio_input_steps` must be None or in 1..proprio_history ({self.proprio_history}), "
                             f"got {self.proprio_input_steps!r}.")
        if self.proprio_history < self.horizon:
            raise ValueError(
                f"`proprio_history` ({self.proprio_history}) must be >= `horizon` ({self.horizon}): the last "
                "N proprio output tokens predict the N future states."
            )
        if (self.image_history_frames - 1) * self.image_history_stride > self.proprio_history - 1:
            raise ValueError(
                f"The image history spans {(self.image_history_frames - 1) * self.image_history_stride} steps "
                f"(image_history_frames={self.image_history_frames}, image_history_stride="
                f"{self.image_history_stride}), more than the proprio history t-{self.proprio_history - 1}..t."
            )
        if len(self.image_target_steps) > self.image_history_frames:
            raise ValueError(
                f"`image_target_steps` {self.image_target_steps} has more entries than "
                f"`image_history_frames` ({self.image_history_frames}): each target is predicted by the "
                "output tokens of one history frame."
            )
        bad = [k for k in self.image_target_steps if not 1 <= k <= self.horizon]
        if bad or len(set(self.image_target_steps)) != len(self.image_target_steps):
            raise ValueError(
                f"`image_target_steps` must be distinct steps in 1..horizon={self.horizon}, got "
                f"{self.image_target_steps}."
            )
        if self.vision_backbone not in RESNET_BACKBONES:
            raise ValueError(f"`vision_backbone` must be one of {RESNET_BACKBONES}, got {self.vision_backbone!r}.")
        if self.pretrained_backbone_weights is not None:
            prefix = f"ResNet{self.vision_backbone.removeprefix('resnet')}_Weights."
            try:
                torchvision.models.get_weight(self.pretrained_backbone_weights)
                known = self.pretrained_backbone_weights.startswith(prefix)
            except (ValueError, KeyError, AttributeError):
                known = False
            if not known:
                raise ValueError(
                    f"`pretrained_backbone_weights` must name torchvision weights of {self.vision_backbone} "
                    f"(e.g. '{prefix}IMAGENET1K_V1') or be None, got {self.pretrained_backbone_weights!r}."
                )
        self._resolve_backbone_defaults()
        if self.dim_model % self.n_heads:
            raise ValueError(
                f"`dim_model` ({self.dim_model}) must be divisible by `n_heads` ({self.n_heads})."
            )
        if self.feedforward_activation not in ("gelu", "relu"):
            raise ValueError(
                f"`feedforward_activation` must be 'gelu' or 'relu', got {self.feedforward_activation!r}."
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"`dropout` must be in [0, 1), got {self.dropout!r}.")
        for name in ("state_loss_weight", "image_loss_weight", "action_loss_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"`{name}` must be >= 0, got {getattr(self, name)!r}.")
        if self.action_loss_weight == 0:
            raise ValueError("`action_loss_weight` (lambda) must be > 0: the policy acts with these actions.")
        if self.state_segments is not None and (
            not self.state_segments or any(int(s) < 1 for s in self.state_segments)
        ):
            raise ValueError(f"`state_segments` must be positive lengths, got {self.state_segments!r}.")
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ValueError(
                "`n_action_steps` must be 1 with temporal ensembling (the policy is queried every step), "
                f"got {self.n_action_steps}."
            )
        if self.runtime not in RUNTIMES:
            raise ValueError(f"`runtime` must be one of {RUNTIMES}, got {self.runtime!r}.")
        if self.image_target_batch_norm not in IMAGE_TARGET_BATCH_NORMS:
            raise ValueError(f"`image_target_batch_norm` must be one of {IMAGE_TARGET_BATCH_NORMS}, "
                             f"got {self.image_target_batch_norm!r}.")
        if self.image_target_encoder not in IMAGE_TARGET_ENCODERS:
            raise ValueError(
                f"`image_target_encoder` must be one of {IMAGE_TARGET_ENCODERS}, got {self.image_target_encoder!r}."
            )
        if not 0.0 <= self.target_ema_decay < 1.0:
            raise ValueError(f"`target_ema_decay` must be in [0, 1), got {self.target_ema_decay!r}.")
        if self.scheduler not in SCHEDULERS:
            raise ValueError(f"`scheduler` must be one of {SCHEDULERS}, got {self.scheduler!r}.")
        if self.optimizer_lr <= 0 or self.optimizer_lr_backbone <= 0:
            raise ValueError(
                f"learning rates must be positive, got optimizer_lr={self.optimizer_lr!r}, "
                f"optimizer_lr_backbone={self.optimizer_lr_backbone!r}."
            )

    def _resolve_backbone_defaults(self) -> None:
        """Backbone settings that are right with and without pretrained weights (see Args)."""
        pretrained = self.pretrained_backbone_weights is not None
        if self.freeze_backbone_stem is None:
            self.freeze_backbone_stem = pretrained
        if self.backbone_norm is None:
            self.backbone_norm = "frozen_batch_norm" if pretrained else "batch_norm"
        if self.optimizer_lr_backbone is None:
            self.optimizer_lr_backbone = PRETRAINED_BACKBONE_LR if pretrained else self.optimizer_lr
        if self.backbone_norm not in BACKBONE_NORMS:
            raise ValueError(f"`backbone_norm` must be one of {BACKBONE_NORMS}, got {self.backbone_norm!r}.")
        if not pretrained and self.freeze_backbone_stem:
            raise ValueError(
                "`freeze_backbone_stem=True` with `pretrained_backbone_weights=None` would freeze conv1, bn1 "
                "and layer1 at their random initial values; set `freeze_backbone_stem=false` (or leave it "
                "unset) or give pretrained weights."
            )
        if not pretrained and self.backbone_norm == "frozen_batch_norm":
            raise ValueError(
                "`backbone_norm='frozen_batch_norm'` with `pretrained_backbone_weights=None` makes every "
                "normalisation layer the identity (random weights have no statistics to freeze); use "
                "'batch_norm' (or leave it unset) or give pretrained weights."
            )
        if pretrained and self.backbone_norm == "group_norm":
            raise ValueError(
                f"`backbone_norm='group_norm'` with `pretrained_backbone_weights="
                f"{self.pretrained_backbone_weights!r}` would discard the batch-norm statistics the weights "
                "were trained with; use 'frozen_batch_norm' (or leave it unset) or train from scratch."
            )

    # ----------------------------------------------------------------- features
    def validate_features(self) -> None:
        if self.robot_state_feature is None:
            raise ValueError(
                f"Viper needs `{OBS_STATE}` among the input features, got {sorted(self.input_features or {})}."
            )
        if not self.image_features and self.env_state_feature is None:
            raise ValueError(
                "Viper needs at least one camera (`observation.images.*`) or `observation.environment_state` "
                f"among the input features, got {sorted(self.input_features or {})}."
            )
        for key, ft in self.image_features.items():
            if len(ft.shape) != 3 or ft.shape[0] != 3:
                raise ValueError(f"Camera `{key}` must have shape (3, height, width), got {tuple(ft.shape)}.")
        state_dim = self.robot_state_feature.shape[0]
        segments = self.resolved_state_segments()
        if sum(segments) != state_dim:
            raise ValueError(
                f"`state_segments` {segments} sum to {sum(segments)}, but `{OBS_STATE}` has {state_dim} dims."
            )

    def resolved_state_segments(self) -> tuple[int, ...]:
        """Segment lengths of the proprio vector used by the static encoding."""
        if self.state_segments is not None:
            return tuple(int(s) for s in self.state_segments)
        d = self.robot_state_feature.shape[0]
        if d == sum(ALOHA_STATE_SEGMENTS):
            return ALOHA_STATE_SEGMENTS
        return (d - 1, 1) if d > 1 else (1,)

    @property
    def uses_images(self) -> bool:
        """Camera features are the exteroceptive input (else the environment state is)."""
        return bool(self.image_features)

    # ------------------------------------------------------------ data windows
    @property
    def image_history_offsets(self) -> list[int]:
        """Offsets of the history frames, oldest first: [-40, -30, -20, -10, 0] by default."""
        return [-(self.image_history_frames - 1 - i) * self.image_history_stride
                for i in range(self.image_history_frames)]

    @property
    def window_shifts(self) -> list[int]:
        """Anchor of each training window of a sample, relative to the sample's t: [0, s, .., (g-1)s]."""
        return [j * self.image_history_stride for j in range(self.windows_per_sample)]

    @property
    def extero_delta_indices(self) -> list[int]:
        """Exteroceptive frames the model uses (camera frames, or environment states): history
        frames, then future target frames, of every training window of a sample, each distinct
        frame once, in time order."""
        frames = self.image_history_offsets + list(self.image_target_steps)
        return sorted({o + shift for o in frames for shift in self.window_shifts})

    @property
    def state_observation_delta_indices(self) -> list[int]:
        """Dense proprio window: H past states (t-H+1..t) and N future ones (t+1..t+N), extended
        to the last training window of a sample (t+(g-1)s+N)."""
        return list(range(1 - self.proprio_history, self.horizon + self.window_shifts[-1] + 1))

    @property
    def observation_delta_indices(self) -> list[int]:
        # LeRobot gives `state_observation_delta_indices` to `observation.state` and this list to
        # every other `observation.*` key: the cameras and the environment state, whichever the
        # dataset has. (An `image_observation_delta_indices` would make LeRobot refuse a dataset
        # without a camera, and the policy's features are unknown when the dataset is built.)
        return self.extero_delta_indices

    def delta_timestamps(self, ds_meta, rename_map: dict[str, str] | None = None) -> dict[str, list[float]]:
        """The `delta_timestamps` of a `LeRobotDataset` for this policy (per-modality windows),
        from LeRobot's own resolver: `LeRobotDataset(..., delta_timestamps=cfg.delta_timestamps(meta))`."""
        from lerobot.datasets.factory import resolve_delta_timestamps

        return resolve_delta_timestamps(self, ds_meta, rename_map)

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.horizon + self.window_shifts[-1]))

    @property
    def reward_delta_indices(self) -> None:
        return None

    # ------------------------------------------------------------------ presets
    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> LRSchedulerConfig | None:
        if self.scheduler == "constant_with_warmup":
            return ConstantWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)
        if self.scheduler == "cosine_annealing_with_warmup":
            return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)
        return None

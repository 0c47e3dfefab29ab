"""The LeRobot env type `viper_aloha`: `--env.type=viper_aloha --env.task=StackCube-v0`."""

from dataclasses import dataclass, field

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from .env import OBS_TYPES
from .simulator import RENDER_PROFILES
from .tasks import get_task


@EnvConfig.register_subclass("viper_aloha")
@dataclass
class ViperAlohaEnvConfig(EnvConfig):
    """The task suite in LeRobot's env factory (lerobot-train's eval and lerobot-eval).

    Args:
        task: one of TransferCube-v0, Insertion-v0, StackCube-v0, CubeStorage-v0.
        episode_length: steps per episode (400 as in the paper).
        obs_type: "pixels_agent_pos" (top camera + joints), "state" (joints + object poses, no
            rendering) or "all".
        observation_height / observation_width: camera image size.
        render_profile: "faithful" (gym-aloha's look) or "fast" (no shadows, no multisampling);
            evaluate with the profile the training dataset was recorded with.
        recording: a dataset folder made by viper-record; if set, the render profile and image
            size are taken from it (`meta/viper_recording.json`), so evaluation renders exactly
            as the demonstrations were rendered.
    """

    task: str | None = "TransferCube-v0"
    fps: int = 50
    episode_length: int = 400
    obs_type: str = "pixels_agent_pos"
    observation_height: int = 480
    observation_width: int = 640
    render_profile: str = "fast"
    render_mode: str = "rgb_array"
    recording: str | None = None
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(14,))})
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
            "pixels/top": f"{OBS_IMAGES}.top",
        })

    def __post_init__(self):
        task = get_task(self.task)  # unknown names fail here, listing the valid ones
        if self.recording is not None:
            from ..demos.recorder import recording_info

            info = recording_info(self.recording)
            self.render_profile = info["render_profile"]
            if info["image_size"] is not None:
                self.observation_height, self.observation_width = info["image_size"]
        if self.obs_type not in OBS_TYPES:
            raise ValueError(f"Unknown obs_type {self.obs_type!r}; valid: {OBS_TYPES}.")
        if self.render_profile not in RENDER_PROFILES:
            raise ValueError(f"Unknown render_profile {self.render_profile!r}; valid: {RENDER_PROFILES}.")
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(14,))
        if self.obs_type in ("pixels_agent_pos", "all"):
            self.features["pixels/top"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3))
        if self.obs_type in ("state", "all"):
            self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(task.env_state_dim,))

    @property
    def package_name(self) -> str:
        return "lerobot_policy_viper.tasks"

    @property
    def gym_id(self) -> str:
        return f"viper_aloha/{self.task.removeprefix('viper_aloha/')}"

    @property
    def gym_kwargs(self) -> dict:
        return {
            "obs_type": self.obs_type,
            "render_mode": self.render_mode,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "render_profile": self.render_profile,
            "max_episode_steps": self.episode_length,
        }

"""LeRobot `Robot`s for deployment paths without hardware: `lerobot-record --robot.type=...` and
`lerobot-rollout` (synchronous or `--inference.type=remote`) drive them exactly as they drive an
SO-101 or an ALOHA. Both declare how LeRobot 0.7.1's rollout may hold them while it waits for
actions (`viper_aloha_sim`: command hold, a no-op; `viper_mock`: position hold).

- `viper_aloha_sim`: one of this package's MuJoCo tasks behind LeRobot's robot interface
  (14 joint positions named as in the recorded datasets, the top camera, actions in the same
  order), one control step per `send_action`; it keeps the episode's reward and success.
- `viper_mock`: a hardware-free robot with any number of joints and cameras of any sizes, whose
  joints follow the commanded positions; observations are deterministic in the step count.
"""

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from gym_aloha.constants import JOINTS
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot

from ..tasks.constants import DEFAULT_RENDER_PROFILE, EPISODE_STEPS, TOP_CAMERA


class _NoCalibration:
    """Simulated robots have no motors to calibrate."""

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass


def _check_action(action: dict, names: list[str]) -> np.ndarray:
    missing = [n for n in names if n not in action]
    if missing:
        raise KeyError(f"Action is missing joints {missing} (got {sorted(action)}).")
    values = np.array([float(action[n]) for n in names])
    if not np.isfinite(values).all():
        bad = [n for n, v in zip(names, values, strict=True) if not np.isfinite(v)]
        raise ValueError(f"Action has non-finite values for joints {bad}.")
    return values


# --------------------------------------------------------------------------- the simulated ALOHA
@RobotConfig.register_subclass("viper_aloha_sim")
@dataclass(kw_only=True)
class ViperAlohaSimConfig(RobotConfig):
    """A viper_aloha task as a robot. One episode per connection, reset with `seed`.

    task: task name (`TransferCube-v0`, ...); seed: the episode's reset seed (object poses);
    image_height / image_width: top-camera size (the recording's); render_profile: as the
    recording's (`fast` / `faithful`); max_steps: episode length after which actions are ignored.
    """

    task: str = "TransferCube-v0"
    seed: int = 100_000
    image_height: int = 96
    image_width: int = 128
    render_profile: str = DEFAULT_RENDER_PROFILE
    max_steps: int = EPISODE_STEPS


class ViperAlohaSim(_NoCalibration, Robot):
    config_class = ViperAlohaSimConfig
    name = "viper_aloha_sim"
    supports_command_hold = True  # LeRobot 0.7.1's rollout holds the robot while it waits for actions

    def __init__(self, config: ViperAlohaSimConfig):
        super().__init__(config)
        self.config = config
        self.env = None
        self._connected = False
        self.steps, self.max_reward, self.success = 0, 0.0, False
        self._obs = None

    @cached_property
    def observation_features(self) -> dict:
        return {**{j: float for j in JOINTS}, TOP_CAMERA: (self.config.image_height, self.config.image_width, 3)}

    @cached_property
    def action_features(self) -> dict:
        return {j: float for j in JOINTS}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def done(self) -> bool:
        """The episode is over: success (as lerobot-eval ends it) or the step budget is spent."""
        return self.success or self.steps >= self.config.max_steps

    def connect(self, calibrate: bool = True) -> None:
        """Start a new episode. The simulator is built on first use, in the thread that drives the
        robot (an EGL context belongs to the thread that made it current: LeRobot's robot client
        connects in its main thread and observes and acts in its control-loop thread)."""
        self.disconnect()
        self._connected = True
        self.steps, self.max_reward, self.success = 0, 0.0, False

    def _env(self):
        if not self._connected:
            raise ConnectionError(f"{self} is not connected.")
        if self.env is None:
            from ..tasks.env import AlohaTaskEnv

            self.env = AlohaTaskEnv(self.config.task, observation_height=self.config.image_height,
                                    observation_width=self.config.image_width,
                                    render_profile=self.config.render_profile)
            self._obs, _ = self.env.reset(seed=self.config.seed)
        return self.env

    def get_observation(self) -> dict:
        self._env()
        return {**dict(zip(JOINTS, self._obs["agent_pos"].tolist(), strict=True)),
                TOP_CAMERA: self._obs["pixels"][TOP_CAMERA]}

    def send_action(self, action: dict) -> dict:
        self._env()
        values = _check_action(action, list(JOINTS))
        if not self.done:
            self._obs, reward, success, _, _ = self.env.step(values)
            self.steps += 1
            self.max_reward = max(self.max_reward, reward)
            self.success = self.success or bool(success)
        return dict(zip(JOINTS, values.tolist(), strict=True))

    def hold(self) -> None:
        """Nothing to do: the simulation advances only on `send_action` (as LeRobot's `SimRobot`)."""

    def disconnect(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
        self._connected = False


# --------------------------------------------------------------------------- a mock robot
@RobotConfig.register_subclass("viper_mock")
@dataclass(kw_only=True)
class ViperMockConfig(RobotConfig):
    """A hardware-free robot: `n_joints` joints named joint_0.pos.. and `cameras` {name: [h, w]}."""

    n_joints: int = 6
    cameras: dict[str, list[int]] = field(default_factory=lambda: {"front": [96, 128], "wrist": [72, 96]})

    def __post_init__(self):
        if self.n_joints < 1:
            raise ValueError(f"`n_joints` must be >= 1, got {self.n_joints}.")
        for name, size in self.cameras.items():
            if len(size) != 2 or min(size) < 8:
                raise ValueError(f"Camera `{name}` needs [height, width] >= 8, got {size}.")


class ViperMock(_NoCalibration, Robot):
    config_class = ViperMockConfig
    name = "viper_mock"
    supports_position_hold = True  # joint_<i>.pos position targets: LeRobot's rollout holds by resending them

    def __init__(self, config: ViperMockConfig):
        super().__init__(config)
        self.config = config
        self.joints = [f"joint_{i}.pos" for i in range(config.n_joints)]
        self._connected = False
        self.position = np.zeros(config.n_joints)
        self.steps = 0

    @cached_property
    def observation_features(self) -> dict:
        return {**{j: float for j in self.joints}, **{c: (h, w, 3) for c, (h, w) in self.config.cameras.items()}}

    @cached_property
    def action_features(self) -> dict:
        return {j: float for j in self.joints}

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        self._connected, self.position, self.steps = True, np.zeros(self.config.n_joints), 0

    def get_observation(self) -> dict:
        if not self._connected:
            raise ConnectionError(f"{self} is not connected.")
        obs = dict(zip(self.joints, self.position.tolist(), strict=True))
        for i, (name, (h, w)) in enumerate(self.config.cameras.items()):
            ramp = np.add.outer(np.arange(h), np.arange(w)) + 7 * self.steps + 50 * i
            obs[name] = np.repeat((ramp % 256).astype(np.uint8)[..., None], 3, axis=-1)
        return obs

    def send_action(self, action: dict) -> dict:
        if not self._connected:
            raise ConnectionError(f"{self} is not connected.")
        self.position = _check_action(action, self.joints)
        self.steps += 1
        return dict(zip(self.joints, self.position.tolist(), strict=True))

    def disconnect(self) -> None:
        self._connected = False

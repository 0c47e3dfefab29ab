"""The recording contract: how a `viper-record` dataset was made, written once by the recorder
(`meta/viper_recording.json`) and read here by everything that must observe as the data did
(the LeRobot env type, the demo, the stability analysis, the benchmarks).
"""

import json
from dataclasses import dataclass
from pathlib import Path

from .constants import CONTROL_FPS, DEFAULT_IMAGE_SIZE, RENDER_PROFILES, TOP_CAMERA

RECORDING_INFO = "meta/viper_recording.json"


@dataclass(frozen=True)
class Recording:
    """What an environment needs to know about a recording to render and observe like it.

    Args:
        task: the task's name.
        render_profile: "faithful" or "fast".
        image_size: (height, width) of the camera, or None for a state-only recording.
        env_state: whether `observation.environment_state` (object poses) was stored.
        camera: the recorded camera.
        fps: frames per second (the control rate).
        script_version: the version of the task's scripted demonstrations
            (`demos.scripted.SCRIPT_VERSIONS`; 1 for recordings made before it was recorded).
    """

    task: str
    render_profile: str
    image_size: tuple[int, int] | None
    env_state: bool
    camera: str = TOP_CAMERA
    fps: int = CONTROL_FPS
    script_version: int = 1

    def __post_init__(self):
        if self.render_profile not in RENDER_PROFILES:
            raise ValueError(f"Unknown render profile {self.render_profile!r} in a recording; valid: {RENDER_PROFILES}.")

    @classmethod
    def read(cls, root: str | Path) -> "Recording":
        """The contract of the dataset at `root` (FileNotFoundError if viper-record did not make it)."""
        path = Path(root) / RECORDING_INFO
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: {root} was not recorded by viper-record.")
        info = json.loads(path.read_text())
        size = info.get("image_size")
        return cls(task=info["task"], render_profile=info["render_profile"],
                   image_size=tuple(size) if size else None,
                   env_state=info.get("env_state", True),  # recordings before the option always stored it
                   camera=info.get("camera", TOP_CAMERA), fps=info.get("fps", CONTROL_FPS),
                   script_version=info.get("script_version", 1))

    @property
    def camera_size(self) -> tuple[int, int]:
        """The size an env renders its camera at to match the recording (gym-aloha's if state-only)."""
        return self.image_size or DEFAULT_IMAGE_SIZE

    def env_kwargs(self) -> dict:
        """`AlohaTaskEnv` keyword arguments that render exactly as this recording did."""
        h, w = self.camera_size
        return {"render_profile": self.render_profile, "observation_height": h, "observation_width": w}


def write_recording_info(root: str | Path, recording: Recording, **extra) -> None:
    """Write the contract (and `extra` facts such as seeds and attempts) into a dataset folder."""
    info = {"task": recording.task, "render_profile": recording.render_profile,
            "image_size": list(recording.image_size) if recording.image_size else None,
            "env_state": recording.env_state, "camera": recording.camera, "fps": recording.fps,
            "script_version": recording.script_version, **extra}
    path = Path(root) / RECORDING_INFO
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(info, indent=2))

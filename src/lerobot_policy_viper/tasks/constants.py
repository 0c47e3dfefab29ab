"""Constants of the task suite, defined once (everything else imports them from here)."""

from gym_aloha.constants import DT

CONTROL_DT = DT  # 0.02 s per control step (10 physics steps of 0.002 s)
CONTROL_FPS = round(1 / CONTROL_DT)  # 50 Hz: recordings, videos and the env's render_fps
EPISODE_STEPS = 400  # steps per episode, as in ACT and the paper
ACTION_DIM = 14  # [left arm 6, left gripper, right arm 6, right gripper]
RENDER_PROFILES = ("faithful", "fast")
DEFAULT_RENDER_PROFILE = "fast"  # what viper-record, the env and the LeRobot env type all default to
DEFAULT_IMAGE_SIZE = (480, 640)  # gym-aloha's camera size
DEFAULT_VIDEO_SIZE = (240, 320)  # lerobot-eval's video frames (`render()`), see the LeRobot env type
TOP_CAMERA = "top"
# The eval-video frame in the observation (`pixels["video"]`, LeRobot: `observation.images.video`), see AlohaTaskEnv.
VIDEO_KEY = "video"
TASK_NAMES = ("TransferCube-v0", "Insertion-v0", "StackCube-v0", "CubeStorage-v0")  # tasks.TASKS, in its order
OBS_TYPES = ("pixels_agent_pos", "state", "all")  # what the env observes (camera + joints, joints + poses, both)

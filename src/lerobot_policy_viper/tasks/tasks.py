"""Task logic of the four bimanual tasks: objects, seeded reset sampling, staged reward 0..4 and
success. Independent of the simulator wrapper except for what it reads (contacts, body poses).

Transfer Cube and Insertion reward exactly as gym-aloha does (same geoms). Stack Cube and Cube
Storage add a final-state check where a contact alone can be fooled: the red cube must rest on
the blue one (or inside the container) and be released.
"""

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .scenes import SceneSource
from .simulator import AlohaSimulator

MAX_REWARD = 4
LEFT, RIGHT = "vx300s_left", "vx300s_right"
# gym-aloha's reward looks at one finger geom per arm ("10_left_gripper_finger").
ALOHA_FINGER = {LEFT: f"{LEFT}/10_left_gripper_finger", RIGHT: f"{RIGHT}/10_left_gripper_finger"}
FINGERS = {arm: (f"{arm}/10_left_gripper_finger", f"{arm}/10_right_gripper_finger") for arm in (LEFT, RIGHT)}
Z_ON_TABLE = 0.05
UPRIGHT = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Task:
    """One task: its scene, its objects (free bodies in qpos order) and their (x, y) ranges.
    `STAGES[k - 1]` says what reward k means (the highest stage is success)."""

    STAGES: ClassVar[tuple[str, ...]] = ()
    name: str
    description: str
    scene: SceneSource
    objects: tuple[str, ...]
    xy_ranges: tuple[tuple[tuple[float, float], tuple[float, float]], ...]

    @property
    def env_state_dim(self) -> int:
        return 7 * len(self.objects)

    def sample_object_qpos(self, rng: np.random.Generator) -> np.ndarray:
        """Object poses for a reset: uniform (x, y) in the task's ranges, z = 0.05, upright."""
        poses = [[rng.uniform(*xr), rng.uniform(*yr), Z_ON_TABLE, *UPRIGHT] for xr, yr in self.xy_ranges]
        return np.concatenate(poses)

    def reward(self, sim: AlohaSimulator) -> int:
        raise NotImplementedError


def touching(contacts: set[frozenset[str]], group_a, group_b) -> bool:
    """Any geom of `group_a` touches any geom of `group_b` (order-insensitive)."""
    a = (group_a,) if isinstance(group_a, str) else group_a
    b = (group_b,) if isinstance(group_b, str) else group_b
    return any(frozenset((x, y)) in contacts for x in a for y in b)


class TransferCube(Task):
    STAGES = ("right gripper on the cube", "cube lifted by the right arm", "left gripper on the cube",
              "cube held off the table by the left arm")

    def reward(self, sim):
        c = sim.contacts()
        left, right = touching(c, "red_box", ALOHA_FINGER[LEFT]), touching(c, "red_box", ALOHA_FINGER[RIGHT])
        on_table = touching(c, "red_box", "table")
        stages = (right, right and not on_table, left, left and not on_table)
        return max((i + 1 for i, ok in enumerate(stages) if ok), default=0)


class Insertion(Task):
    STAGES = ("peg and socket both grasped", "both lifted", "peg touches the socket in the air", "peg inserted")
    SOCKET = ("socket-1", "socket-2", "socket-3", "socket-4")

    def reward(self, sim):
        c = sim.contacts()
        both = touching(c, self.SOCKET, ALOHA_FINGER[LEFT]) and touching(c, "red_peg", ALOHA_FINGER[RIGHT])
        airborne = not touching(c, "red_peg", "table") and not touching(c, self.SOCKET, "table")
        stages = (both, both and airborne, touching(c, "red_peg", self.SOCKET) and airborne,
                  touching(c, "red_peg", "pin"))
        return max((i + 1 for i, ok in enumerate(stages) if ok), default=0)


class StackCube(Task):
    STAGES = ("a cube grasped", "red cube lifted", "red cube on the blue one", "stacked and released")

    def reward(self, sim):
        c = sim.contacts()
        red_held, blue_held = touching(c, "red_box", FINGERS[RIGHT]), touching(c, "blue_box", FINGERS[LEFT])
        red_on_table, blue_on_table = touching(c, "red_box", "table"), touching(c, "blue_box", "table")
        red_on_blue = touching(c, "red_box", "blue_box")
        released = not touching(c, "red_box", FINGERS[LEFT] + FINGERS[RIGHT])
        stages = (
            red_held or blue_held,
            red_held and not red_on_table,
            red_on_blue and not red_on_table,
            red_on_blue and blue_on_table and not red_on_table and released and self._stacked(sim),
        )
        return max((i + 1 for i, ok in enumerate(stages) if ok), default=0)

    @staticmethod
    def _stacked(sim) -> bool:
        red, blue = sim.body_pos("red_box"), sim.body_pos("blue_box")
        return np.linalg.norm(red[:2] - blue[:2]) < 0.02 and 0.03 < red[2] - blue[2] < 0.05


class CubeStorage(Task):
    STAGES = ("cube or container grasped", "cube lifted", "cube in the container", "released on its floor")
    CONTAINER = ("container_floor", "container_wall_px", "container_wall_nx", "container_wall_py",
                 "container_wall_ny")

    def reward(self, sim):
        c = sim.contacts()
        cube_held = touching(c, "red_box", FINGERS[RIGHT])
        container_held = touching(c, self.CONTAINER, FINGERS[LEFT])
        cube_on_table = touching(c, "red_box", "table")
        released = not touching(c, "red_box", FINGERS[LEFT] + FINGERS[RIGHT])
        inside = self._inside(sim)
        stages = (
            cube_held or container_held,
            cube_held and not cube_on_table,
            inside and not cube_on_table,
            inside and released and touching(c, "red_box", "container_floor"),
        )
        return max((i + 1 for i, ok in enumerate(stages) if ok), default=0)

    @staticmethod
    def _inside(sim) -> bool:
        cube, box = sim.body_pos("red_box"), sim.body_pos("container")
        return bool(np.all(np.abs(cube[:2] - box[:2]) < 0.05) and cube[2] < box[2] + 0.05)


_TRANSFER = SceneSource("bimanual_viperx_transfer_cube.xml", "bimanual_viperx_end_effector_transfer_cube.xml")
_INSERTION = SceneSource("bimanual_viperx_insertion.xml", "bimanual_viperx_end_effector_insertion.xml")
_LEFT_XY, _RIGHT_XY = ((-0.2, -0.1), (0.4, 0.6)), ((0.1, 0.2), (0.4, 0.6))

TASKS: dict[str, Task] = {
    "TransferCube-v0": TransferCube(
        "TransferCube-v0", "Pick up the red cube with the right arm and hand it over to the left arm.",
        _TRANSFER, ("red_box_joint",), (((0.0, 0.2), (0.4, 0.6)),)),
    "Insertion-v0": Insertion(
        "Insertion-v0", "Pick up the red peg and the blue socket, and insert the peg into the socket.",
        _INSERTION, ("red_peg_joint", "blue_socket_joint"), (_RIGHT_XY, _LEFT_XY)),
    "StackCube-v0": StackCube(
        "StackCube-v0", "Place the blue cube at the centre with the left arm, then stack the red cube on it.",
        SceneSource(_TRANSFER.joint_file, _TRANSFER.ee_file, "stack"), ("red_box_joint", "blue_box_joint"),
        (_RIGHT_XY, _LEFT_XY)),
    "CubeStorage-v0": CubeStorage(
        "CubeStorage-v0", "Move the blue container to the centre with the left arm, and put the red cube in it.",
        SceneSource(_TRANSFER.joint_file, _TRANSFER.ee_file, "storage"), ("red_box_joint", "container_joint"),
        (_RIGHT_XY, _LEFT_XY)),
}


def get_task(name: str) -> Task:
    """The task called `name` (with or without the `viper_aloha/` namespace)."""
    key = name.removeprefix("viper_aloha/")
    if key not in TASKS:
        raise ValueError(f"Unknown task {name!r}; valid tasks: {sorted(TASKS)}.")
    return TASKS[key]

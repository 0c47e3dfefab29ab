"""Scripted waypoint policies of the four tasks, for the end-effector (mocap) scenes.

A policy is two lists of waypoints (step t, xyz, quaternion, gripper 1 = open / 0 = closed), one
per arm, built from the initial mocap poses and object poses; between waypoints xyz, the raw
quaternion and the gripper are interpolated linearly (as ACT's scripted policies do). The
waypoints are those of facts §3, except that Insertion has its own tuning (see
`insertion_waypoints`) and the right arm of Stack Cube and Cube Storage never holds still while it
waits (`WAIT_FROM`, `WAIT_TO`).
"""

from dataclasses import dataclass

import mujoco
import numpy as np

ARM_BASE_XY = {"left": np.array([-0.469, 0.5]), "right": np.array([0.469, 0.5])}


@dataclass(frozen=True)
class Waypoint:
    t: int
    xyz: np.ndarray
    quat: np.ndarray
    gripper: float


def rotate(quat: np.ndarray, axis, degrees: float) -> np.ndarray:
    """quat * rotation(axis, degrees) (Hamilton product, as pyquaternion's `q * Quaternion(...)`)."""
    r, out = np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(r, np.asarray(axis, dtype=np.float64), np.deg2rad(degrees))
    mujoco.mju_mulQuat(out, np.asarray(quat, dtype=np.float64), r)
    return out


def interpolate(waypoints: list[Waypoint], t: int) -> np.ndarray:
    """[xyz, quat, gripper] at step t, linear between the bracketing waypoints."""
    if t >= waypoints[-1].t:
        w = waypoints[-1]
        return np.concatenate([w.xyz, w.quat, [w.gripper]])
    i = max(k for k, w in enumerate(waypoints) if w.t <= t)
    a, b = waypoints[i], waypoints[i + 1]
    f = (t - a.t) / (b.t - a.t)
    return np.concatenate([a.xyz + f * (b.xyz - a.xyz), a.quat + f * (b.quat - a.quat),
                           [a.gripper + f * (b.gripper - a.gripper)]])


class WaypointPolicy:
    """Mocap action [left xyz quat gripper, right xyz quat gripper] (16,) at each step."""

    def __init__(self, left: list[Waypoint], right: list[Waypoint]):
        for side, wps in (("left", left), ("right", right)):
            ts = [w.t for w in wps]
            if ts != sorted(ts) or len(set(ts)) != len(ts) or ts[0] != 0:
                raise ValueError(f"{side} waypoints must start at t=0 with increasing steps, got {ts}.")
        self.left, self.right = left, right

    def __call__(self, t: int) -> np.ndarray:
        return np.concatenate([interpolate(self.left, t), interpolate(self.right, t)])


def _wp(t, xyz, quat, gripper) -> Waypoint:
    return Waypoint(t, np.asarray(xyz, dtype=np.float64), np.asarray(quat, dtype=np.float64), float(gripper))


def _start(pose: np.ndarray) -> Waypoint:
    return _wp(0, pose[:3], pose[3:], 0)


def _grasp_quats(init_left: np.ndarray, init_right: np.ndarray, pitch: float = 60) -> tuple[np.ndarray, np.ndarray]:
    """Grasp orientations: initial orientation rotated +pitch (left) / -pitch (right) about y.

    60 deg is ACT's; Stack Cube and Cube Storage use 70 deg, which reaches objects near the arms'
    bases (x = -+0.2) and the far corners of the ranges (EE-pass success 36/40 -> 39/40 on Stack Cube).
    """
    return rotate(init_left[3:], [0, 1, 0], pitch), rotate(init_right[3:], [0, 1, 0], -pitch)


def transfer_cube_waypoints(init_left, init_right, objects) -> WaypointPolicy:
    box = objects[:3]
    meet = np.array([0, 0.5, 0.25])
    _, q_right = _grasp_quats(init_left, init_right)
    q_meet_left = rotate([1, 0, 0, 0], [1, 0, 0], 90)
    left = [_start(init_left),
            _wp(100, meet + [-0.1, 0, -0.02], q_meet_left, 1),
            _wp(260, meet + [0.02, 0, -0.02], q_meet_left, 1),
            _wp(310, meet + [0.02, 0, -0.02], q_meet_left, 0),
            _wp(360, meet + [-0.1, 0, -0.02], [1, 0, 0, 0], 0),
            _wp(400, meet + [-0.1, 0, -0.02], [1, 0, 0, 0], 0)]
    right = [_start(init_right),
             _wp(90, box + [0, 0, 0.08], q_right, 1),
             _wp(130, box + [0, 0, -0.015], q_right, 1),
             _wp(170, box + [0, 0, -0.015], q_right, 0),
             _wp(200, meet + [0.05, 0, 0], q_right, 0),
             _wp(220, meet, q_right, 0),
             _wp(310, meet, q_right, 1),
             _wp(360, meet + [0.1, 0, 0], q_right, 1),
             _wp(400, meet + [0.1, 0, 0], q_right, 1)]
    return WaypointPolicy(left, right)


def facing(quat: np.ndarray, target_xyz: np.ndarray, arm: str) -> np.ndarray:
    """`quat` turned about the world z axis so the gripper faces `target_xyz` from the arm's base."""
    d = target_xyz[:2] - ARM_BASE_XY[arm]
    yaw = np.degrees(np.arctan2(d[1], d[0] if arm == "left" else -d[0]))
    r, out = np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(r, np.array([0.0, 0.0, 1.0]), np.deg2rad(yaw if arm == "left" else -yaw))
    mujoco.mju_mulQuat(out, r, np.asarray(quat, dtype=np.float64))
    return out


def insertion_waypoints(init_left, init_right, objects, placed=None) -> WaypointPolicy:
    """ACT's insertion schedule with this project's tuning (ACT's waypoints succeed 0/20 here):

    - both grippers pitch 75 deg and turn to face their object from the arm's base while grasping
      (the thin peg and socket near the range corners are missed otherwise), and turn back to
      face each other for the meet;
    - closed-loop alignment: once both objects are held facing each other (`placed`, observed at
      the re-planning step), the right arm corrects the peg's height and depth by the measured
      peg-socket offset, and both push in further than ACT's +-0.05 (with grasps near the
      objects' centres the peg's tip only just reaches the pin there).
    """
    peg, socket = objects[:3], objects[7:10]
    meet = np.array([0, 0.5, 0.15])
    lift_right = 0.00715
    down = np.array([0, 0, -0.03])
    offset = np.zeros(3) if placed is None else np.array([0, *(placed[8:10] - placed[1:3])])
    q_left, q_right = _grasp_quats(init_left, init_right, pitch=75)
    grasp_left, grasp_right = facing(q_left, socket, "left"), facing(q_right, peg, "right")
    left = [_start(init_left),
            _wp(120, socket + [0, 0, 0.08], grasp_left, 1),
            _wp(170, socket + down, grasp_left, 1),
            _wp(220, socket + down, grasp_left, 0),
            _wp(285, meet + [-0.1, 0, 0], q_left, 0),
            _wp(340, meet + [-0.05, 0, 0], q_left, 0),
            _wp(380, meet + [-0.03, 0, 0], q_left, 0),
            _wp(400, meet + [-0.03, 0, 0], q_left, 0)]
    right = [_start(init_right),
             _wp(120, peg + [0, 0, 0.08], grasp_right, 1),
             _wp(170, peg + down, grasp_right, 1),
             _wp(220, peg + down, grasp_right, 0),
             _wp(285, meet + [0.1, 0, lift_right], q_right, 0),
             _wp(300, meet + [0.1, 0, lift_right] + offset, q_right, 0),
             _wp(340, meet + [0.05, 0, lift_right] + offset, q_right, 0),
             _wp(380, meet + [0.02, 0, lift_right] + offset, q_right, 0),
             _wp(400, meet + [0.02, 0, lift_right] + offset, q_right, 0)]
    return WaypointPolicy(left, right)


# The version of each task's scripted demonstrations, written into its recordings
# (`meta/viper_recording.json`, "script_version"; recordings without it are version 1) so that
# results on older demonstrations are told apart. Stack Cube and Cube Storage 1: facts §3 (the right
# arm held still at its wait point from step 200 to 270); 2: that arm drifts while it waits (below).
SCRIPT_VERSIONS = {"TransferCube-v0": 1, "Insertion-v0": 1, "StackCube-v0": 2, "CubeStorage-v0": 2}

# Where the right arm of Stack Cube and Cube Storage waits for the left arm: it drifts from the
# first point (step 200) to the second (step 270), inwards and up, instead of holding still as in
# facts §3. A still arm for 70 steps (longer than the 50-step proprio history) gives inputs that
# cannot tell when to leave, and a policy re-planning every step postponed its departure there
# (benchmarks/results/replanning/); along the drift the arm's own position says how long it has waited.
WAIT_FROM, WAIT_TO = np.array([0.15, 0.5, 0.15]), np.array([0.12, 0.5, 0.2])


def _right_pick_and_drop(init_right, cube, q_right, over, drop, retreat) -> list[Waypoint]:
    """Right arm of Stack Cube and Cube Storage: pick the red cube, drift beside the centre while
    the left arm places its object (`WAIT_FROM` -> `WAIT_TO`), move over the target, lower,
    release, retreat."""
    return [_start(init_right),
            _wp(90, cube + [0, 0, 0.12], q_right, 1),
            _wp(130, cube + [0, 0, -0.015], q_right, 1),
            _wp(170, cube + [0, 0, -0.015], q_right, 0),
            _wp(200, WAIT_FROM, q_right, 0),
            _wp(270, WAIT_TO, q_right, 0),
            _wp(320, over, q_right, 0),
            _wp(360, drop, q_right, 0),
            _wp(370, drop, q_right, 1),
            _wp(400, retreat, q_right, 1)]


def stack_cube_waypoints(init_left, init_right, objects, placed=None) -> WaypointPolicy:
    """`placed`: object poses once the left arm has put the blue cube down; the red cube is then
    stacked where the blue one actually is (the centre, until observed)."""
    red, blue = objects[:3], objects[7:10]
    centre = np.array([0, 0.5, 0.05])
    target = centre if placed is None else np.array([placed[7], placed[8], centre[2]])
    q_left, q_right = _grasp_quats(init_left, init_right, pitch=70)
    left = [_start(init_left),
            _wp(90, blue + [0, 0, 0.08], q_left, 1),
            _wp(140, blue + [0, 0, -0.015], q_left, 1),
            _wp(165, blue + [0, 0, -0.015], q_left, 0),
            _wp(210, centre + [0, 0, 0.1], q_left, 0),
            _wp(260, centre, q_left, 0),
            _wp(270, centre, q_left, 1),
            _wp(300, centre + [-0.15, 0, 0.15], q_left, 1),
            _wp(400, centre + [-0.15, 0, 0.15], q_left, 1)]
    right = _right_pick_and_drop(init_right, red, q_right, over=target + [0, 0, 0.1], drop=target + [0, 0, 0.05],
                                 retreat=target + [0.15, 0, 0.15])
    return WaypointPolicy(left, right)


def cube_storage_waypoints(init_left, init_right, objects, placed=None) -> WaypointPolicy:
    """`placed`: object poses once the left arm has let go of the container; the cube is then
    dropped where the container actually is (the centre, until observed)."""
    cube, container = objects[:3], objects[7:10]
    centre = np.array([0, 0.5, 0.1])
    target = centre if placed is None else np.array([placed[7], placed[8], centre[2]])
    wall = np.array([0, -0.06, 0])  # the left gripper takes the container's near wall
    q_left, q_right = _grasp_quats(init_left, init_right, pitch=70)
    half_open = 0.7
    left = [_start(init_left),
            _wp(90, container + wall + [0, 0, 0.15], q_left, half_open),
            _wp(150, container + wall + [0, 0, 0.05], q_left, half_open),
            _wp(170, container + wall + [0, 0, 0.05], q_left, 0),
            _wp(230, centre + wall + [0, 0, 0.05], q_left, 0),
            _wp(260, centre + wall, q_left, 0),
            _wp(270, centre + wall, q_left, half_open),
            _wp(300, centre + [-0.15, 0, 0.15], q_left, half_open),
            _wp(400, centre + [-0.15, 0, 0.15], q_left, half_open)]
    right = _right_pick_and_drop(init_right, cube, q_right, over=target + [0, 0, 0.05], drop=target + [0, 0, 0.02],
                                 retreat=target + [0.15, 0, 0.15])
    return WaypointPolicy(left, right)


class ScriptedDemo:
    """The scripted policy of one task. Open loop from the initial object poses, except that a
    task may re-plan its remaining waypoints once, at `replan_at`, from the object poses then."""

    def __init__(self, builder, init_left, init_right, objects, replan_at: int | None = None):
        self._build = lambda placed=None: builder(init_left, init_right, objects, *([] if placed is None else [placed]))
        self.policy = self._build()
        self.replan_at = replan_at

    def __call__(self, t: int, object_qpos: np.ndarray) -> np.ndarray:
        if t == self.replan_at:
            self.policy = self._build(object_qpos)
        return self.policy(t)


# task -> (waypoint builder, re-planning step or None)
SCRIPTS = {
    "TransferCube-v0": (transfer_cube_waypoints, None),
    "Insertion-v0": (insertion_waypoints, 286),
    "StackCube-v0": (stack_cube_waypoints, 280),
    "CubeStorage-v0": (cube_storage_waypoints, 280),
}


def scripted_demo(task_name: str, init_left, init_right, objects) -> ScriptedDemo:
    builder, replan_at = SCRIPTS[task_name]
    return ScriptedDemo(builder, init_left, init_right, objects, replan_at)

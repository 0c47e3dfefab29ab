"""Scripted waypoint policies of the four tasks, for the end-effector (mocap) scenes.

A policy is two lists of waypoints (step t, xyz, quaternion, gripper 1 = open / 0 = closed), one
per arm, built from the initial mocap poses and object poses; between waypoints xyz, the raw
quaternion and the gripper are interpolated linearly (as ACT's scripted policies do). The
waypoints are those of facts §3; Insertion has its own tuning (see `insertion_waypoints`).
"""

from dataclasses import dataclass

import mujoco
import numpy as np

EPISODE_STEPS = 400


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


def _grasp_quats(init_left: np.ndarray, init_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grasp orientations: initial orientation rotated +60 deg (left) / -60 deg (right) about y."""
    return rotate(init_left[3:], [0, 1, 0], 60), rotate(init_right[3:], [0, 1, 0], -60)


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


def insertion_waypoints(init_left, init_right, objects) -> WaypointPolicy:
    peg, socket = objects[:3], objects[7:10]
    meet = np.array([0, 0.5, 0.15])
    lift_right = 0.00715
    q_left, q_right = _grasp_quats(init_left, init_right)
    left = [_start(init_left),
            _wp(120, socket + [0, 0, 0.08], q_left, 1),
            _wp(170, socket + [0, 0, -0.03], q_left, 1),
            _wp(220, socket + [0, 0, -0.03], q_left, 0),
            _wp(285, meet + [-0.1, 0, 0], q_left, 0),
            _wp(340, meet + [-0.05, 0, 0], q_left, 0),
            _wp(400, meet + [-0.05, 0, 0], q_left, 0)]
    right = [_start(init_right),
             _wp(120, peg + [0, 0, 0.08], q_right, 1),
             _wp(170, peg + [0, 0, -0.03], q_right, 1),
             _wp(220, peg + [0, 0, -0.03], q_right, 0),
             _wp(285, meet + [0.1, 0, lift_right], q_right, 0),
             _wp(340, meet + [0.05, 0, lift_right], q_right, 0),
             _wp(400, meet + [0.05, 0, lift_right], q_right, 0)]
    return WaypointPolicy(left, right)


def stack_cube_waypoints(init_left, init_right, objects) -> WaypointPolicy:
    red, blue = objects[:3], objects[7:10]
    centre = np.array([0, 0.5, 0.05])
    q_left, q_right = _grasp_quats(init_left, init_right)
    left = [_start(init_left),
            _wp(90, blue + [0, 0, 0.08], q_left, 1),
            _wp(140, blue + [0, 0, -0.015], q_left, 1),
            _wp(165, blue + [0, 0, -0.015], q_left, 0),
            _wp(210, centre + [0, 0, 0.1], q_left, 0),
            _wp(260, centre, q_left, 0),
            _wp(270, centre, q_left, 1),
            _wp(300, centre + [-0.15, 0, 0.15], q_left, 1),
            _wp(400, centre + [-0.15, 0, 0.15], q_left, 1)]
    wait = centre + [0.15, 0, 0.1]
    right = [_start(init_right),
             _wp(90, red + [0, 0, 0.12], q_right, 1),
             _wp(130, red + [0, 0, -0.015], q_right, 1),
             _wp(170, red + [0, 0, -0.015], q_right, 0),
             _wp(200, wait, q_right, 0),
             _wp(270, wait, q_right, 0),
             _wp(320, centre + [0, 0, 0.1], q_right, 0),
             _wp(360, centre + [0, 0, 0.05], q_right, 0),
             _wp(370, centre + [0, 0, 0.05], q_right, 1),
             _wp(400, centre + [0.15, 0, 0.15], q_right, 1)]
    return WaypointPolicy(left, right)


def cube_storage_waypoints(init_left, init_right, objects) -> WaypointPolicy:
    cube, container = objects[:3], objects[7:10]
    centre = np.array([0, 0.5, 0.1])
    wall = np.array([0, -0.06, 0])  # the left gripper takes the container's near wall
    q_left, q_right = _grasp_quats(init_left, init_right)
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
    wait = np.array([0, 0.5, 0.05]) + [0.15, 0, 0.1]
    right = [_start(init_right),
             _wp(90, cube + [0, 0, 0.12], q_right, 1),
             _wp(130, cube + [0, 0, -0.015], q_right, 1),
             _wp(170, cube + [0, 0, -0.015], q_right, 0),
             _wp(200, wait, q_right, 0),
             _wp(270, wait, q_right, 0),
             _wp(320, centre + [0, 0, 0.05], q_right, 0),
             _wp(360, centre + [0, 0, 0.02], q_right, 0),
             _wp(370, centre + [0, 0, 0.02], q_right, 1),
             _wp(400, centre + [0.15, 0, 0.15], q_right, 1)]
    return WaypointPolicy(left, right)


SCRIPTS = {
    "TransferCube-v0": transfer_cube_waypoints,
    "Insertion-v0": insertion_waypoints,
    "StackCube-v0": stack_cube_waypoints,
    "CubeStorage-v0": cube_storage_waypoints,
}

"""One scripted demonstration: end-effector pass -> joint trajectory -> replay in the joint scene.

1. The waypoint policy drives the mocap bodies of the end-effector scene; the joint trajectory is
   qpos at every step, with the gripper entries replaced by the normalised commanded gripper.
2. The joint-controlled environment is reset to the same object poses and the trajectory is
   replayed as actions (action t = the end-effector pass's joints after step t), rendering the
   observations there. Only replays that succeed become demonstrations.
"""

from dataclasses import dataclass

import numpy as np

from ..tasks.env import AlohaTaskEnv
from ..tasks.scenes import build_model
from ..tasks.simulator import AlohaSimulator
from ..tasks.tasks import MAX_REWARD, get_task
from ..tasks.constants import EPISODE_STEPS
from .scripted import scripted_demo


@dataclass
class Episode:
    """A replayed demonstration: per-step observations before the action, and the actions."""

    seed: int
    object_qpos: np.ndarray
    states: np.ndarray  # (T, 14) agent_pos
    env_states: np.ndarray  # (T, 7 * n_objects)
    actions: np.ndarray  # (T, 14)
    images: np.ndarray | None  # (T, h, w, 3) uint8 top camera, or None
    rewards: np.ndarray  # (T,) reward after each action
    scripted_max_reward: int  # in the end-effector pass

    @property
    def success(self) -> bool:
        return int(self.rewards.max()) == MAX_REWARD


def scripted_joint_trajectory(task_name: str, object_qpos: np.ndarray, steps: int = EPISODE_STEPS):
    """Run the waypoint policy in the end-effector scene. Returns ((steps + 1, 14) joints, max reward)."""
    task = get_task(task_name)
    sim = AlohaSimulator(build_model(task.scene, end_effector=True), render_profile="fast")
    sim.reset(object_qpos)
    policy = scripted_demo(task.name, sim.mocap_pose(0), sim.mocap_pose(1), object_qpos)
    joints, best = [sim.agent_pos], 0
    first = policy(0, object_qpos)
    for t in range(steps):
        action = policy(t, sim.object_qpos)
        sim.step(action)
        q = sim.agent_pos
        q[6], q[13] = action[7], action[15]  # normalised commanded grippers
        joints.append(q)
        best = max(best, task.reward(sim))
    joints[0][6], joints[0][13] = first[7], first[15]
    return np.stack(joints), best


def record_episode(env: AlohaTaskEnv, seed: int, steps: int = EPISODE_STEPS) -> Episode:
    """One demonstration for `seed` (object poses drawn by the env's seeded reset)."""
    obs, info = env.reset(seed=seed)
    object_qpos = info["object_qpos"]
    joints, scripted_best = scripted_joint_trajectory(env.task, object_qpos, steps)
    states, env_states, images, rewards = [], [], [], []
    for t in range(steps):
        states.append(obs["agent_pos"])
        env_states.append(env.sim.object_qpos)
        if "pixels" in obs:
            images.append(obs["pixels"][env.cameras[0]])
        obs, reward, *_ = env.step(joints[t + 1])
        rewards.append(reward)
    return Episode(
        seed=seed, object_qpos=object_qpos, states=np.stack(states), env_states=np.stack(env_states),
        actions=joints[1 : steps + 1].copy(), images=np.stack(images) if images else None,
        rewards=np.asarray(rewards), scripted_max_reward=scripted_best)

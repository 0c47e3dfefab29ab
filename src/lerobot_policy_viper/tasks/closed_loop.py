"""The closed loop, written once: observation -> preprocessor -> `select_action` -> postprocessor
-> env step. The demo, the stability analysis, the benchmarks and the examples all run it.

Also here: the rule that picks an env's observations from a policy's input features, and the
env that observes as a recording did.
"""

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES

from .constants import EPISODE_STEPS
from .env import AlohaTaskEnv
from .recording import Recording


def obs_type_for(input_features: dict) -> str:
    """The env observations a policy needs: the camera(s) and joints if it reads a camera, else the
    joints and object poses ("state", nothing rendered); both if it reads both."""
    cameras = any(k.startswith(OBS_IMAGES) for k in input_features)
    if cameras and OBS_ENV_STATE in input_features:
        return "all"
    return "pixels_agent_pos" if cameras else "state"


def make_env(task: str, input_features: dict, recording: Recording | None = None, **kwargs) -> AlohaTaskEnv:
    """An env for a policy with `input_features`, rendering as `recording` did (if given)."""
    settings = {"obs_type": obs_type_for(input_features), **(recording.env_kwargs() if recording else {})}
    return AlohaTaskEnv(task, **{**settings, **kwargs})


@dataclass
class Episode:
    """What one closed-loop episode did."""

    seed: int
    success: bool
    steps: int
    max_reward: float
    ms_per_action: list[float] = field(default_factory=list)  # preprocess + select_action + postprocess
    rewards: list[float] = field(default_factory=list)  # the task's reward (its stage) after each step
    alarm_step: int | None = None  # the first step at which the policy's monitor raised its alarm (env 0)


# Hooks (all optional):
#   perturb(t, env) -> bool        before observing step t; True if it changed the simulation
#   on_action(t, batch, action)    after select_action (normalised batch and action, before postprocessing)
#   override(t, action) -> action  on the env action (numpy) before the step
Perturb = Callable[[int, AlohaTaskEnv], bool]
OnAction = Callable[[int, dict, torch.Tensor], None]
Override = Callable[[int, np.ndarray], np.ndarray]


def _alarm(policy) -> bool:
    """Whether the policy's monitor (if any, and if it raises alarms) has raised one for env 0."""
    alarm = getattr(getattr(policy, "monitor", None), "alarm", False)
    return bool(np.asarray(alarm).reshape(-1)[0]) if np.size(alarm) else False


def run_episode(policy, preprocessor, postprocessor, env: AlohaTaskEnv, seed: int, max_steps: int = EPISODE_STEPS,
                perturb: Perturb | None = None, on_action: OnAction | None = None,
                override: Override | None = None, start: tuple[int, np.ndarray] | None = None) -> Episode:
    """One episode of `policy` in `env` from the seeded reset; it ends at success (as in
    lerobot-eval) or after `max_steps`. `start=(t0, physics_state)` continues an episode instead:
    the simulation set to `physics_state` (`AlohaSimulator.get_state`) at step t0, the policy's
    histories afresh; `steps` still counts from 0."""
    obs, _ = env.reset(seed=seed)
    policy.reset()
    t0 = 0
    if start is not None:
        t0, state = start
        env.sim.set_state(state)
        obs = env.observation()
    result = Episode(seed=seed, success=False, steps=t0, max_reward=0.0)
    for t in range(t0, max_steps):
        if perturb is not None and perturb(t, env):
            obs = env.observation()
        start = time.perf_counter()
        batch = preprocessor(preprocess_observation(obs))
        with torch.inference_mode():
            action = policy.select_action(batch)
        if on_action is not None:
            on_action(t, batch, action)
        if result.alarm_step is None and _alarm(policy):
            result.alarm_step = t
        command = postprocessor(action)[0].numpy()
        result.ms_per_action.append(1000 * (time.perf_counter() - start))
        if override is not None:
            command = override(t, command)
        obs, reward, terminated, truncated, info = env.step(command)
        result.steps, result.max_reward = t + 1, max(result.max_reward, float(reward))
        result.rewards.append(float(reward))
        if info["is_success"]:
            result.success = True
            break
        if terminated or truncated:
            break
    return result

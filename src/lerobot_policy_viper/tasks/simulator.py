"""The simulator wrapper: one MuJoCo scene of two ViperX arms at 50 Hz, with joint control (the
environment) or mocap control (the scripted demonstrations), contacts and rendering."""

import atexit
import functools
import weakref

import mujoco
import numpy as np
from gym_aloha.constants import (
    PUPPET_GRIPPER_POSITION_CLOSE,
    START_ARM_POSE,
    normalize_puppet_gripper_position,
    unnormalize_puppet_gripper_position,
)

from .constants import CONTROL_DT, DEFAULT_RENDER_PROFILE, RENDER_PROFILES
from .scenes import N_ROBOT_QPOS

ARM_QPOS = {"left": slice(0, 6), "right": slice(8, 14)}  # arm joints in qpos (the fingers follow each arm)
# gym-aloha's initial mocap poses of the end-effector scenes (left, right).
MOCAP_START = (np.array([-0.31718881, 0.5, 0.29525084, 1, 0, 0, 0]),
               np.array([0.31718881, 0.49999888, 0.29525084, 1, 0, 0, 0]))


def apply_render_profile(model: mujoco.MjModel, profile: str) -> None:
    """`faithful`: the scene's own look (4096 shadow map, 4x multisampling, as gym-aloha renders);
    `fast`: no shadow map and no multisampling (the software rasteriser's main costs)."""
    if profile not in RENDER_PROFILES:
        raise ValueError(f"Unknown render profile {profile!r}; valid: {RENDER_PROFILES}.")
    if profile == "fast":
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0


UNSTABLE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                     mujoco.mjtWarning.mjWARN_BADQACC)


class AlohaSimulator:
    """MjModel + MjData of one scene; `step` advances one 50 Hz control step (10 physics steps).

    Joint scenes take 14 targets [left arm 6, left gripper (0 closed..1 open), right arm 6, right
    gripper]; end-effector scenes take [left xyz+quat, left gripper, right xyz+quat, right gripper].
    """

    def __init__(self, model: mujoco.MjModel, render_profile: str = DEFAULT_RENDER_PROFILE):
        apply_render_profile(model, render_profile)
        self.model = model
        self.data = mujoco.MjData(model)
        self.end_effector = model.nmocap == 2
        self.n_substeps = round(CONTROL_DT / model.opt.timestep)
        self._geom_names = [model.geom(i).name for i in range(model.ngeom)]
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        # Renderers are closed by close(), when the simulator is collected, or at interpreter exit by
        # a hook registered after MuJoCo's own (atexit runs last-in first-out, so it runs before
        # MuJoCo terminates the EGL display, and Renderer.__del__ never meets a torn-down module).
        self._exit_hook = functools.partial(_close_renderers, self._renderers)
        weakref.finalize(self, _release_renderers, self._renderers, self._exit_hook).atexit = False

    # ---- state
    def reset(self, object_qpos: np.ndarray) -> None:
        """Robot at gym-aloha's start pose, objects at `object_qpos` (7 per free body)."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:N_ROBOT_QPOS] = START_ARM_POSE
        self.data.qpos[N_ROBOT_QPOS:] = object_qpos
        if self.end_effector:
            for i, pose in enumerate(MOCAP_START):
                self.data.mocap_pos[i], self.data.mocap_quat[i] = pose[:3], pose[3:]
            g = PUPPET_GRIPPER_POSITION_CLOSE
            self.data.ctrl[:] = [g, -g, g, -g]
        else:
            self.data.ctrl[:] = START_ARM_POSE
        mujoco.mj_forward(self.model, self.data)

    def get_state(self) -> np.ndarray:
        """The full integration state (qpos, qvel, act, warm start, ctrl, mocap, time, ...)."""
        state = np.empty(mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        return state

    def set_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)

    def step(self, action: np.ndarray) -> None:
        self.data.ctrl[:] = self._mocap_ctrl(action) if self.end_effector else self._joint_ctrl(action)
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)

    @property
    def unstable(self) -> bool:
        """MuJoCo met a NaN or huge qpos, qvel or qacc since the last reset. It then resets the
        physics to the model's default state by itself and goes on, so what follows is no longer
        the episode (`AlohaTaskEnv.step` ends it)."""
        return any(self.data.warning[w].number for w in UNSTABLE_WARNINGS)

    @staticmethod
    def _joint_ctrl(a: np.ndarray) -> np.ndarray:
        gl, gr = unnormalize_puppet_gripper_position(a[6]), unnormalize_puppet_gripper_position(a[13])
        return np.concatenate([a[:6], [gl, -gl], a[7:13], [gr, -gr]])

    def _mocap_ctrl(self, a: np.ndarray) -> np.ndarray:
        for i, pose in enumerate((a[:7], a[8:15])):
            self.data.mocap_pos[i], self.data.mocap_quat[i] = pose[:3], pose[3:]
        gl, gr = unnormalize_puppet_gripper_position(a[7]), unnormalize_puppet_gripper_position(a[15])
        return np.array([gl, -gl, gr, -gr])

    @property
    def agent_pos(self) -> np.ndarray:
        """[left arm 6, left gripper (normalised), right arm 6, right gripper] from qpos."""
        q = self.data.qpos
        return np.concatenate([q[:6], [normalize_puppet_gripper_position(q[6])],
                               q[8:14], [normalize_puppet_gripper_position(q[14])]])

    @property
    def object_qpos(self) -> np.ndarray:
        """Poses of the free bodies (xyz + quaternion each), the environment state."""
        return self.data.qpos[N_ROBOT_QPOS:].copy()

    # ---- perturbations (the simulator's own layout, then forward kinematics)
    def move_object(self, index: int, offset: np.ndarray) -> None:
        """Translate free body `index` by `offset` (x, y, z metres) and stop it; the robot is untouched."""
        n_objects = (self.model.nq - N_ROBOT_QPOS) // 7
        if not 0 <= index < n_objects:
            raise ValueError(f"object index must be in 0..{n_objects - 1}, got {index!r}.")
        qpos, qvel = N_ROBOT_QPOS + 7 * index, N_ROBOT_QPOS + 6 * index  # free joint: 7 qpos, 6 dofs
        self.data.qpos[qpos : qpos + 3] += np.resize(np.asarray(offset, dtype=float), 3)
        self.data.qvel[qvel : qvel + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def offset_arm(self, arm: str, offset: np.ndarray) -> None:
        """Add `offset` (6 radians, or one value for all) to the joints of arm "left" or "right"."""
        if arm not in ARM_QPOS:
            raise ValueError(f"arm must be one of {sorted(ARM_QPOS)}, got {arm!r}.")
        self.data.qpos[ARM_QPOS[arm]] += np.resize(np.asarray(offset, dtype=float), 6)
        mujoco.mj_forward(self.model, self.data)

    def mocap_pose(self, i: int) -> np.ndarray:
        return np.concatenate([self.data.mocap_pos[i], self.data.mocap_quat[i]])

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def contacts(self) -> set[frozenset[str]]:
        """Geom-name pairs in contact, order-insensitive."""
        names = self._geom_names
        return {frozenset((names[c.geom1], names[c.geom2])) for c in self.data.contact[: self.data.ncon]}

    # ---- rendering
    def render(self, camera: str, height: int, width: int) -> np.ndarray:
        """(height, width, 3) uint8 frame of `camera`; one renderer per size, made on first use."""
        renderer = self._renderers.get((height, width))
        if renderer is None:
            vis = self.model.vis.global_
            vis.offwidth, vis.offheight = max(vis.offwidth, width), max(vis.offheight, height)
            renderer = mujoco.Renderer(self.model, height, width)
            if not self._renderers:
                atexit.register(self._exit_hook)
            self._renderers[(height, width)] = renderer
        renderer.update_scene(self.data, camera=camera)
        return renderer.render()

    @property
    def renders(self) -> bool:
        return bool(self._renderers)

    def close(self) -> None:
        _release_renderers(self._renderers, self._exit_hook)


def _release_renderers(renderers: dict, exit_hook) -> None:
    atexit.unregister(exit_hook)
    _close_renderers(renderers)


def _close_renderers(renderers: dict) -> None:
    for renderer in renderers.values():
        renderer.close()
    renderers.clear()

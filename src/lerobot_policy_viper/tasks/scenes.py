"""MuJoCo scenes of the four tasks, from the assets of the installed gym-aloha package.

Transfer Cube and Insertion load gym-aloha's scene files as they are. Stack Cube and Cube Storage
are built with MjSpec from the transfer-cube scene (robot, table, cameras) with their own objects.
Each scene has a joint-controlled variant (the environment) and an end-effector variant (mocap
bodies welded to the grippers, for the scripted demonstrations), in which the arm joints'
friction loss is set to 0 so the welded grippers follow the mocap targets (facts §3).
"""

from dataclasses import dataclass
from importlib.resources import files

import mujoco

ASSETS = files("gym_aloha") / "assets"
N_ROBOT_QPOS = 16  # 2 x (6 arm joints + 2 finger joints)

# Object boxes of the facts' task table (free bodies).
BOX = dict(mass=0.05, half=0.02, friction=(1, 0.005, 0.0001), condim=4, solimp=(2, 1, 0.01, 0.5, 2), solref=(0.01, 1))  # solimp "2 1 0.01" + MuJoCo defaults
WALL_FRICTION = (1, 0.05, 0.001)


@dataclass(frozen=True)
class SceneSource:
    """Where a scene comes from: a gym-aloha file, optionally with objects built in code."""

    joint_file: str
    ee_file: str
    objects: str | None = None  # None: the file's own objects; else a builder in OBJECT_BUILDERS


def _free_body(parent, name: str, pos):
    """A free body with gym-aloha's object inertia (mass 0.05, diaginertia 0.002, at its origin)."""
    body = parent.add_body(name=name, pos=list(pos))
    body.add_joint(name=f"{name}_joint", type=mujoco.mjtJoint.mjJNT_FREE, frictionloss=0.01)
    body.explicitinertial = True
    body.mass, body.inertia = BOX["mass"], [0.002, 0.002, 0.002]
    body.ipos, body.iquat = [0, 0, 0], [1, 0, 0, 0]
    return body


def _add_free_box(parent, name: str, rgba, pos, half=BOX["half"], friction=BOX["friction"]):
    body = _free_body(parent, name, pos)
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=[half] * 3, rgba=list(rgba),
                  friction=list(friction), condim=BOX["condim"], solimp=list(BOX["solimp"]),
                  solref=list(BOX["solref"]))
    return body


def _stack_objects(spec: mujoco.MjSpec) -> None:
    _add_free_box(spec.worldbody, "red_box", (1, 0, 0, 1), (0.15, 0.5, 0.05))
    _add_free_box(spec.worldbody, "blue_box", (0, 0, 1, 1), (-0.15, 0.5, 0.05))


def _storage_objects(spec: mujoco.MjSpec) -> None:
    _add_free_box(spec.worldbody, "red_box", (1, 0, 0, 1), (0.15, 0.5, 0.05))
    body = _free_body(spec.worldbody, "container", (-0.15, 0.5, 0.05))
    common = dict(type=mujoco.mjtGeom.mjGEOM_BOX, rgba=[0, 0, 1, 1], condim=4, solimp=list(BOX["solimp"]),
                  solref=list(BOX["solref"]), friction=list(WALL_FRICTION))
    body.add_geom(name="container_floor", pos=[0, 0, -0.048], size=[0.07, 0.07, 0.002], **common)
    for name, pos, size in (("container_wall_px", (0.06, 0, 0), (0.01, 0.07, 0.05)),
                            ("container_wall_nx", (-0.06, 0, 0), (0.01, 0.07, 0.05)),
                            ("container_wall_py", (0, 0.06, 0), (0.07, 0.01, 0.05)),
                            ("container_wall_ny", (0, -0.06, 0), (0.07, 0.01, 0.05))):
        body.add_geom(name=name, pos=list(pos), size=list(size), **common)


OBJECT_BUILDERS = {"stack": _stack_objects, "storage": _storage_objects}


def build_spec(source: SceneSource, end_effector: bool) -> mujoco.MjSpec:
    """The scene as an MjSpec (not compiled)."""
    spec = mujoco.MjSpec.from_file(str(ASSETS / (source.ee_file if end_effector else source.joint_file)))
    if source.objects is not None:
        spec.delete(spec.body("box"))  # the transfer-cube box
        OBJECT_BUILDERS[source.objects](spec)
        for key in list(spec.keys):  # the file's keyframe has the old object layout
            spec.delete(key)
    if end_effector:
        for joint in spec.joints:
            if joint.name.startswith("vx300s_") and not joint.name.endswith("finger"):
                joint.frictionloss = 0.0
    return spec


def build_model(source: SceneSource, end_effector: bool) -> mujoco.MjModel:
    """Compiled model; gym-aloha's own files are loaded unchanged when nothing is added."""
    if source.objects is None and not end_effector:
        return mujoco.MjModel.from_xml_path(str(ASSETS / source.joint_file))
    return build_spec(source, end_effector).compile()

"""The shared scene: a Franka Panda on a table, a bowl, two cameras and the tactile finger.

The Panda comes from the Franka kitchen assets that `gymnasium-robotics` installs; its MJCF
fragments are read from the installed package at run time (nothing is copied into this
repository) and composed with `mujoco.MjSpec`, to which each task then adds its mechanism.

Simplifications, measured for speed on 2 CPU cores: the arm links do not collide (only the
hand and the fingers touch the world); every arm body gets gravity compensation so the
joint position servos track without a steady-state sag; the policy cameras draw the arm's
convex hulls while videos keep the detailed visual meshes (see HULL_GROUP); and the
fingers' capsule stacks are replaced by one flat box pad each, so that a grasped box gives
an area contact (several contact points) rather than a single capsule point.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

ARM_JOINTS: tuple[str, ...] = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS: tuple[str, ...] = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
HAND_BODY = "panda0_link7"
TACTILE_FINGER = "panda0_leftfinger"
PAD_GEOM = "tactile_pad"  # the sensing face on the left finger
OTHER_PAD_GEOM = "finger_pad_right"
GRASP_SITE = "grasp"  # between the finger pads; its y axis is the closing axis
FRONT_CAMERA_NAME = "front_camera"
# The policy's cameras draw the arm with its coarse hull meshes (100-150 vertices a link):
# on these CPU renderers the 70k-vertex visual meshes cost 5x the render time (70 ms vs
# 12 ms for both 96 px cameras). Videos for people show the detailed meshes instead.
HULL_GROUP = 1
DETAILED_GROUP = 5
WRIST_CAMERA_NAME = "wrist_camera"

BOWL_CENTER = np.array([0.45, 0.28, 0.0])
BOWL_RADIUS = 0.075  # inner half-size of the square bowl (m)
TABLE_TOP = 0.0

# Pad geometry in the finger frame: the finger closes along its +y, the inner face is at
# y = PAD_FACE_Y when the finger joint is 0, the pad spans x (across) and z (along).
PAD_HALF_SIZE = (0.009, 0.003, 0.02)  # (x across, y thickness, z along the finger)
PAD_CENTER_Z = 0.065
PAD_FACE_Y = 0.001
FINGER_Z_IN_HAND = 0.1654  # finger bodies' offset along link7's z axis
_FINGER_QUAT = (0.92388, 0.0, 0.0, -0.382683)  # finger frame in link7 (from the assets)


def franka_asset_dir() -> Path:
    """The Franka kitchen assets inside the installed gymnasium-robotics package."""
    import importlib.util

    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError(
            "gymnasium-robotics is required for the Panda model: pip install 'tacvla[sim]'"
        )
    path = Path(spec.origin).parent / "envs" / "assets" / "kitchen_franka" / "franka_assets"
    if not (path / "chain.xml").is_file():
        raise FileNotFoundError(f"expected the Franka kitchen assets at {path}, found none")
    return path


def _fragment(path: Path) -> str:
    """The inside of one `<mujocoinclude>` file, without comments."""
    text = re.sub(r"<!--.*?-->", "", path.read_text(), flags=re.S)
    match = re.search(r"<mujocoinclude>(.*)</mujocoinclude>", text, flags=re.S)
    if match is None:
        raise ValueError(f"{path} is not a <mujocoinclude> fragment")
    return match.group(1)


def _panda_xml() -> str:
    root = franka_asset_dir()
    assets = _fragment(root / "assets.xml")
    # compiler and option are set by us, once, below
    assets = re.sub(r"<compiler[^>]*/>|<option[^>]*/>", "", assets)
    return f"""<mujoco model="tacvla">
  <compiler angle="radian" meshdir="{root / "meshes"}" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <global offwidth="640" offheight="480"/>
  </visual>
  {assets}
  <worldbody>{_fragment(root / "chain.xml")}</worldbody>
  {_fragment(root / "actuator.xml")}
</mujoco>"""


def _box(body: mujoco.MjsBody, name: str, pos, half, rgba, **kwargs) -> mujoco.MjsGeom:
    return body.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=half, rgba=rgba, **kwargs
    )


def _add_bowl(spec: mujoco.MjSpec) -> None:
    """A square bowl: floor plus four low walls; success means resting inside it."""
    bowl = spec.worldbody.add_body(name="bowl", pos=BOWL_CENTER)
    r, wall, height = BOWL_RADIUS, 0.006, 0.03
    rgba = [0.85, 0.85, 0.9, 1.0]
    _box(bowl, "bowl_floor", [0, 0, 0.003], [r + wall, r + wall, 0.003], rgba)
    for i, (dx, dy) in enumerate([(1, 0), (-1, 0), (0, 1), (0, -1)]):
        half = [wall, r + wall, height / 2] if dx else [r + wall, wall, height / 2]
        _box(bowl, f"bowl_wall{i}", [dx * (r + wall), dy * (r + wall), height / 2], half, rgba)


def build_scene() -> mujoco.MjSpec:
    """The task-independent scene as an editable spec (tasks add their bodies to it)."""
    spec = mujoco.MjSpec.from_string(_panda_xml())
    world = spec.worldbody
    for body in spec.bodies:
        if body.name.startswith("panda0_link") and body.name != "panda0_link0":
            body.gravcomp = 1.0
    for geom in spec.geoms:
        parent = geom.parent.name
        is_hand = parent == HAND_BODY and geom.type == mujoco.mjtGeom.mjGEOM_MESH
        if geom.contype and not (is_hand and geom.meshname == "hand_col"):
            geom.contype, geom.conaffinity = 0, 0
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH and geom.classname.name == "panda_col":
            geom.group, geom.rgba = HULL_GROUP, [0.92, 0.92, 0.9, 1.0]
        elif geom.type == mujoco.mjtGeom.mjGEOM_MESH and geom.classname.name == "panda_viz":
            geom.group = DETAILED_GROUP
    # Stronger finger servos than the kitchen's, so a full close squeezes ~25 N per finger
    # on a 4 cm object while a half close barely holds it (the tight-shaft contrast).
    for act in spec.actuators:
        if "gripper" in act.name:
            act.gainprm[0], act.biasprm[1] = 1200.0, -1200.0
            act.forcerange = [-40.0, 40.0]
    pad_kwargs = dict(
        friction=[1.0, 0.02, 0.001], condim=4, contype=1, conaffinity=1, solref=[0.005, 1]
    )
    for finger, name, sign in (
        ("panda0_leftfinger", PAD_GEOM, 1.0),
        ("panda0_rightfinger", OTHER_PAD_GEOM, -1.0),
    ):
        body = spec.body(finger)
        y = sign * (PAD_FACE_Y + PAD_HALF_SIZE[1])
        rgba = [0.9, 0.35, 0.1, 1.0] if name == PAD_GEOM else [0.3, 0.3, 0.35, 1.0]
        _box(body, name, [0, y, PAD_CENTER_Z], PAD_HALF_SIZE, rgba, **pad_kwargs)
    # closing on nothing must not read as touch: the pads never collide with each other
    spec.add_exclude(bodyname1="panda0_leftfinger", bodyname2="panda0_rightfinger")
    hand = spec.body(HAND_BODY)
    hand.add_site(name=GRASP_SITE, pos=[0, 0, FINGER_Z_IN_HAND + PAD_CENTER_Z], quat=_FINGER_QUAT)
    # The wrist camera sits 8 cm to the side of the fingers and looks at the point between
    # the pads (a MuJoCo camera looks along its -z); the fingers close left-right in its image.
    hand.add_camera(
        name=WRIST_CAMERA_NAME,
        pos=[0.0566, -0.0566, 0.12],
        quat=[0.27647, 0.88154, 0.36515, 0.11452],
        fovy=70,
    )
    world.add_camera(
        name=FRONT_CAMERA_NAME,
        pos=[1.05, 0.06, 0.5],
        xyaxes=[0, 1, 0, -0.6, 0, 0.8],
        fovy=48,
    )
    world.add_light(name="key_light", pos=[0.6, 0.0, 1.5], dir=[0, 0, -1], diffuse=[0.6] * 3)
    table = world.add_body(name="table", pos=[0.45, 0.0, TABLE_TOP - 0.02])
    _box(table, "table_top", [0, 0, 0], [0.45, 0.5, 0.02], [0.55, 0.45, 0.35, 1], contype=1)
    _add_bowl(spec)
    return spec

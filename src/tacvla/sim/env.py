"""The gymnasium environment: one task, the Panda, two cameras and the tactile pad.

Action (7,) float32 at 10 Hz, each component clipped to its range (out-of-range values are
clipped, NaN or inf raise ValueError):
    [0:3] end-effector (grasp site) delta position, world frame, m per step, |.| <= 0.03
    [3:6] end-effector delta rotation, world-frame axis-angle, rad per step, |.| <= 0.2
    [6]   gripper command in [0, 1]: 0 = fully open, 1 = fully closed; intermediate values
          are a position target, so when an object blocks the fingers they squeeze with a
          force that grows with the command (a weak grip is a low command).
The deltas move a target pose that the controller tracks at physics rate; the target is
kept within 4 cm of the real pose so pushing against an obstacle saturates instead of
winding up further. `position_steps` says where a position delta starts: "target" (the
default) adds it to the target, so deltas the hand cannot follow (against an object it
holds on a locked mount) add up in a target the observation does not show, up to those
4 cm (`results/diagnosis/windup/`); "hand" (beyond the paper) starts it from the hand's
measured position, so the target leads the hand by at most one delta, as on a robot
whose delta controller steps from the measured pose. Rotation deltas always move the
target's rotation.

Observation (keys from `tacvla.keys`): both camera images (H, W, 3) uint8, the tactile map
(15, 8) float32 counts, the state (17,) float32 named by STATE_NAMES, the prompt, and the
point cloud (512, 3) float32 when `point_cloud=True`. Privileged state is observed only
with `privileged=True` (`keys.ENVIRONMENT_STATE`: the object's pose, for recording and
for diagnostic policies; no benchmarked method reads it); `info` carries `success`,
`contact_true` (the pad truly touches something), and `object_in_hand` for analysis.
"""

from __future__ import annotations

import string

import gymnasium as gym
import mujoco
import numpy as np

from tacvla import keys
from tacvla.contact_rule import ContactRule
from tacvla.sim import point_cloud as cloud
from tacvla.sim import scene
from tacvla.sim.controller import DOWN_ROTATION, READY_Q, CartesianController
from tacvla.sim.perturbations import blank, get_condition
from tacvla.sim.spaces import (
    ACTION_DIM,
    ACTION_HIGH,
    ACTION_LOW,
    ENVIRONMENT_STATE_DIM,
    STATE_DIM,
    rotation_6d,
)
from tacvla.sim.tactile_pad import SensorConfig, TactilePad
from tacvla.sim.tasks import TASKS, make_task

PHYSICS_STEPS = 50  # 0.002 s each: one 10 Hz control step
HOME_POS = np.array([0.45, 0.0, 0.25])
TARGET_LEASH = 0.04  # m: the target pose stays this close to the real one
TARGET_LOW = np.array([0.2, -0.4, 0.005])
TARGET_HIGH = np.array([0.8, 0.45, 0.5])
POSITION_STEPS = ("target", "hand")  # where a position delta starts (`TacVLAEnv`)
RENDER_SIZE = (240, 320)


class TacVLAEnv(gym.Env):
    """One of the five tasks (see `tacvla.sim.tasks`). Build it with `make_env`."""

    # gymnasium declares `metadata` as a plain attribute of Env; a ClassVar would clash
    metadata = {"render_modes": ["rgb_array"], "render_fps": keys.FPS}  # noqa: RUF012

    def __init__(
        self,
        task: str,
        *,
        seed: int | None = None,
        image_size: int = 96,
        condition: str = "nominal",
        point_cloud: bool = False,
        privileged: bool = False,
        render_mode: str | None = None,
        max_steps: int | None = None,
        position_steps: str = "target",
    ):
        if position_steps not in POSITION_STEPS:
            raise ValueError(
                f"position_steps: expected one of {POSITION_STEPS}, got {position_steps!r}"
            )
        self.position_steps = position_steps
        self.task = make_task(task)
        self.condition = get_condition(condition)
        if self.condition.human_disturbance and not self.task.supports_disturbance:
            raise ValueError(
                f"condition 'human_disturbance' is defined for the in-box task, got task {task!r}"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.image_size = image_size
        self.use_point_cloud = point_cloud
        self.privileged = privileged
        self.max_steps = max_steps or self.task.max_steps
        spec = scene.build_scene()
        self.task.build(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.task.bind(self.model)
        self.controller = CartesianController(self.model)
        self.pad = TactilePad(
            self.model,
            SensorConfig(
                dead_fraction=self.condition.tactile_dead_fraction,
                drift_rate=self.condition.tactile_drift_rate,
            ),
        )
        self._light_diffuse = self.model.light_diffuse.copy()
        self._headlight = (
            self.model.vis.headlight.diffuse.copy(),
            self.model.vis.headlight.ambient.copy(),
        )
        self.renderer = mujoco.Renderer(self.model, image_size, image_size)
        self._video_renderer: mujoco.Renderer | None = None
        self._fast_rendering(self.renderer)
        self.action_space = gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        image_space = gym.spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
        spaces: dict[str, gym.Space] = {
            keys.FRONT_IMAGE: image_space,
            keys.WRIST_IMAGE: image_space,
            keys.TACTILE: gym.spaces.Box(0.0, 255.0, keys.TACTILE_SHAPE, dtype=np.float32),
            keys.STATE: gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), dtype=np.float32),
            keys.PROMPT: gym.spaces.Text(max_length=300, charset=string.printable),
        }
        if point_cloud:
            spaces[keys.POINT_CLOUD] = gym.spaces.Box(
                -np.inf, np.inf, (cloud.NUM_POINTS, 3), dtype=np.float32
            )
        if privileged:
            spaces[keys.ENVIRONMENT_STATE] = gym.spaces.Box(
                -np.inf, np.inf, (ENVIRONMENT_STATE_DIM,), dtype=np.float32
            )
        self.observation_space = gym.spaces.Dict(spaces)
        self._seed = seed
        self.step_count = 0

    @staticmethod
    def _fast_rendering(renderer: mujoco.Renderer) -> None:
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False

    # ----- gymnasium API ------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=self._seed if seed is None else seed)
        self._seed = None  # the constructor's seed applies to the first reset only
        rng = self.np_random
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.controller.arm_qpos] = READY_Q
        self.controller.solve_home(self.data, HOME_POS, DOWN_ROTATION)
        self.data.qpos[self.controller.finger_qpos] = 0.04
        self.data.ctrl[self.controller.arm_act] = self.controller.home_q
        self.data.ctrl[self.controller.finger_act] = 0.04
        self.task.initialize(self.model, self.data, rng)
        self.model.light_diffuse[:] = self._light_diffuse * self.condition.light_gain
        diffuse, ambient = self._headlight
        self.model.vis.headlight.diffuse[:] = diffuse * self.condition.light_gain
        self.model.vis.headlight.ambient[:] = ambient * self.condition.light_gain
        mujoco.mj_forward(self.model, self.data)
        self.target_pos = self.ee_pos()
        self.target_rot = self.ee_rot()
        self.grip = 0.0
        self.pad.reset(np.random.default_rng(rng.integers(2**63)))
        self.step_count = 0
        self.disturbed = False
        self.lift_start: float | None = None
        return self._observation(), self._info()

    def step(self, action):
        self.advance(action)
        info = self._info()
        terminated = info["success"]
        truncated = self.step_count >= self.max_steps
        return self._observation(), float(terminated), terminated, truncated, info

    def advance(self, action) -> None:
        """One control step of physics (validate, clip, track, perturb) without rendering
        an observation: what `step` does first; benchmarks time it alone."""
        raw = np.asarray(action)
        if raw.dtype.kind not in "biuf":  # a complex action would be cast, dropping its imag
            raise ValueError(f"action: expected real numbers, got dtype {raw.dtype}")
        action = raw.astype(np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action: expected shape ({ACTION_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action: expected finite values, got {action.tolist()}")
        action = np.clip(action, ACTION_LOW, ACTION_HIGH)
        self._move_target(action[:3], action[3:6])
        self.grip = float(action[6])
        for i in range(PHYSICS_STEPS):
            if i % self.controller.config.ik_every == 0:
                self.controller.apply(self.data, self.target_pos, self.target_rot, self.grip)
            self.task.physics_step(self.model, self.data)
            mujoco.mj_step(self.model, self.data)
        self.step_count += 1
        self._maybe_disturb()

    def render(self):
        if self._video_renderer is None:
            self._video_renderer = mujoco.Renderer(self.model, *RENDER_SIZE)
            self._fast_rendering(self._video_renderer)
            self._video_option = mujoco.MjvOption()
            self._video_option.geomgroup[scene.HULL_GROUP] = 0
            self._video_option.geomgroup[scene.DETAILED_GROUP] = 1
        self._video_renderer.update_scene(
            self.data, camera=scene.FRONT_CAMERA_NAME, scene_option=self._video_option
        )
        return self._video_renderer.render()

    def close(self):
        for renderer in (self.renderer, self._video_renderer):
            if renderer is not None:
                renderer.close()

    # ----- robot --------------------------------------------------------------------
    def ee_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.controller.site_id].copy()

    def ee_rot(self) -> np.ndarray:
        return self.data.site_xmat[self.controller.site_id].reshape(3, 3).copy()

    @property
    def step_origin(self) -> np.ndarray:
        """(3,) where the next position delta starts (`position_steps`): the target's
        position, or the hand's."""
        return self.target_pos if self.position_steps == "target" else self.ee_pos()

    def _move_target(self, dpos: np.ndarray, drot: np.ndarray) -> None:
        target = np.clip(self.step_origin + dpos, TARGET_LOW, TARGET_HIGH)
        offset = target - self.ee_pos()
        norm = np.linalg.norm(offset)
        if norm > TARGET_LEASH:
            offset *= TARGET_LEASH / norm
        self.target_pos = self.ee_pos() + offset
        quat, rotation = np.empty(4), np.empty(9)
        mujoco.mju_mat2Quat(quat, self.target_rot.reshape(9))
        angle = np.linalg.norm(drot)
        if angle > 1e-9:
            turn = np.empty(4)
            mujoco.mju_axisAngle2Quat(turn, drot / angle, angle)
            mujoco.mju_mulQuat(quat, turn, quat)  # world-frame rotation applied on the left
        mujoco.mju_quat2Mat(rotation, quat)
        self.target_rot = rotation.reshape(3, 3)

    @property
    def contact_rule(self) -> ContactRule:
        """The contact rule calibrated for this env's pad (what demonstrations record)."""
        return self.pad.config.contact_rule

    def pad_touches(self) -> bool:
        """Privileged: whether the tactile pad is in contact with anything."""
        pad = self.pad.geom_id
        return any(pad in (c.geom1, c.geom2) for c in self.data.contact[: self.data.ncon])

    def object_in_hand(self) -> bool:
        """Privileged: both finger pads touch the object."""
        pads = {self.pad.geom_id, self.model.geom(scene.OTHER_PAD_GEOM).id}
        touching = set()
        for c in self.data.contact[: self.data.ncon]:
            pair = {c.geom1, c.geom2}
            if pair & self.task.object_geoms:
                touching |= pair & pads
        return touching == pads

    def success(self) -> bool:
        """Object off its mount, in the bowl, released (not held), gripper opened."""
        return (
            self.task.released(self.data)
            and self.task.in_bowl(self.data)
            and not self.object_in_hand()
            and self.grip < 0.5
        )

    def _maybe_disturb(self) -> None:
        """Human disturbance: once lifting begins, put the object back in the box, once."""
        if not self.condition.human_disturbance or self.disturbed:
            return
        if self.object_in_hand() and self.lift_start is None:
            self.lift_start = float(self.task.object_pos(self.data)[2])
        if (
            self.lift_start is not None
            and self.task.object_pos(self.data)[2] > self.lift_start + 0.03
        ):
            self.task.disturb(self.model, self.data, self.np_random)
            mujoco.mj_forward(self.model, self.data)
            self.disturbed = True

    # ----- observation --------------------------------------------------------------
    def _image(self, camera: str) -> np.ndarray:
        self.renderer.update_scene(self.data, camera=camera)
        return self.renderer.render().copy()

    def _observation(self) -> dict:
        front = self._image(scene.FRONT_CAMERA_NAME)
        front_blocked = self.condition.front_blocked(self.step_count)
        if front_blocked:
            front = blank(front)
        wrist = self.task.wrist_view(self._image(scene.WRIST_CAMERA_NAME))
        state = np.concatenate(
            [
                self.ee_pos(),
                rotation_6d(self.ee_rot()),
                [self.controller.gripper_width(self.data)],
                self.data.qpos[self.controller.arm_qpos],
            ]
        ).astype(np.float32)
        obs = {
            keys.FRONT_IMAGE: front,
            keys.WRIST_IMAGE: wrist,
            keys.TACTILE: self.pad.read(self.data),
            keys.STATE: state,
            keys.PROMPT: self.task.prompt,
        }
        if self.use_point_cloud:
            # The cloud comes from the front camera's depth: when that camera is blocked, the
            # occluder at its lens leaves no point inside the workspace crop (all zeros).
            world = np.empty((0, 3)) if front_blocked else self._front_depth_points()
            obs[keys.POINT_CLOUD] = cloud.workspace_cloud(world, self.np_random)
        if self.privileged:
            obs[keys.ENVIRONMENT_STATE] = self.environment_state()
        return obs

    def environment_state(self) -> np.ndarray:
        """Privileged (9,) float32: the object's position and rotation (6-D, as the state's)."""
        rotation = self.data.xmat[self.task.ids["object"]].reshape(3, 3)
        return np.concatenate([self.task.object_pos(self.data), rotation_6d(rotation)]).astype(
            np.float32
        )

    def _front_depth_points(self) -> np.ndarray:
        self.renderer.enable_depth_rendering()
        self.renderer.update_scene(self.data, camera=scene.FRONT_CAMERA_NAME)
        depth = self.renderer.render()
        self.renderer.disable_depth_rendering()
        return cloud.depth_to_points(depth, self.model, self.data, scene.FRONT_CAMERA_NAME)

    def _info(self) -> dict:
        return {
            "success": self.success(),
            "contact_true": self.pad_touches(),
            "object_in_hand": self.object_in_hand(),
        }


def make_env(
    task: str,
    *,
    seed: int | None = None,
    image_size: int = 96,
    condition: str = "nominal",
    point_cloud: bool = False,
    privileged: bool = False,
    render_mode: str | None = None,
    max_steps: int | None = None,
    position_steps: str = "target",
) -> TacVLAEnv:
    """Build one task's environment. `task` is one of `TASKS`; `condition` one of
    `tacvla.sim.perturbations.CONDITIONS`; `position_steps` one of `POSITION_STEPS`.
    Deterministic for a seed."""
    if task not in TASKS:
        raise ValueError(f"task: expected one of {sorted(TASKS)}, got {task!r}")
    return TacVLAEnv(
        task,
        seed=seed,
        image_size=image_size,
        condition=condition,
        point_cloud=point_cloud,
        privileged=privileged,
        render_mode=render_mode,
        max_steps=max_steps,
        position_steps=position_steps,
    )


def gym_id(task: str) -> str:
    """The registered gymnasium id of a task: `tight_shaft` -> `TacVLA/TightShaft-v0`."""
    return "TacVLA/" + "".join(part.capitalize() for part in task.split("_")) + "-v0"


def register_envs() -> None:
    """Register every task with gymnasium (`gymnasium.make("TacVLA/InBox-v0")`); `import
    tacvla.sim` calls it. Registering twice is harmless."""
    for task_name in TASKS:
        if gym_id(task_name) not in gym.registry:
            gym.register(
                id=gym_id(task_name),
                entry_point="tacvla.sim.env:make_env",
                kwargs={"task": task_name},
                max_episode_steps=make_task(task_name).max_steps,
            )

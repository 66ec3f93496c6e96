"""One suite over every task: spec, determinism, rest stability, touch, expert success, and
where position steps start (the controller's target, or the hand)."""

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_until

from tacvla import keys
from tacvla.sim import ACTION_DIM, STATE_DIM, TASKS, make_demonstrator, make_env
from tacvla.sim.demonstrator import Demonstrator
from tacvla.task_facts import TASK_FACTS, TASK_IDS

ALL_TASKS = sorted(TASKS)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_observation_spec(env_cache, task):
    env, _ = env_cache(task)
    obs, info = env.reset(seed=0)
    assert set(obs) == {keys.FRONT_IMAGE, keys.WRIST_IMAGE, keys.TACTILE, keys.STATE, keys.PROMPT}
    for key in keys.IMAGE_KEYS:
        assert obs[key].shape == (96, 96, 3) and obs[key].dtype == np.uint8
    assert obs[keys.TACTILE].shape == keys.TACTILE_SHAPE and obs[keys.TACTILE].dtype == np.float32
    assert obs[keys.STATE].shape == (STATE_DIM,) and obs[keys.STATE].dtype == np.float32
    assert obs[keys.PROMPT] == env.task.prompt and obs[keys.PROMPT].endswith("bowl.")
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (ACTION_DIM,)
    assert set(info) == {"success", "contact_true", "object_in_hand"}
    assert not info["success"]


@pytest.mark.parametrize("task", ALL_TASKS)
def test_same_seed_same_episode(task):
    def rollout():
        env = make_env(task, seed=3)
        obs, _ = env.reset()
        actions = np.random.default_rng(0).uniform(-0.02, 0.02, (4, 7))
        for action in actions:
            obs, *_ = env.step(action)
        env.close()
        return obs

    first, second = rollout(), rollout()
    for key in (keys.FRONT_IMAGE, keys.WRIST_IMAGE, keys.TACTILE, keys.STATE):
        np.testing.assert_array_equal(first[key], second[key])


@pytest.mark.parametrize("task", ALL_TASKS)
def test_seeds_randomize_the_scene(env_cache, task):
    env, _ = env_cache(task)
    env.reset(seed=0)
    a = env.task.object_pos(env.data)
    env.reset(seed=1)
    assert np.linalg.norm(env.task.object_pos(env.data) - a) > 1e-3


@pytest.mark.parametrize("task", ALL_TASKS)
def test_stable_at_rest(env_cache, task):
    env, _ = env_cache(task)
    obs, _ = env.reset(seed=2)
    ee, obj = env.ee_pos(), env.task.object_pos(env.data)
    for _ in range(8):
        obs, *_ = env.step(np.zeros(7))
    assert np.linalg.norm(env.ee_pos() - ee) < 0.005
    assert np.linalg.norm(env.task.object_pos(env.data) - obj) < 0.002
    assert not env.contact_rule.contact(obs[keys.TACTILE])


@pytest.mark.parametrize("task", ALL_TASKS)
def test_touch_reads_on_grasp_only(env_cache, task):
    env, expert = env_cache(task)
    obs = run_until(env, expert, "descend")
    assert not env.contact_rule.contact(obs[keys.TACTILE])
    assert not env.pad_touches()
    obs = run_until(env, expert, "lift")
    assert env.contact_rule.contact(obs[keys.TACTILE])
    assert env.pad_touches() and env.object_in_hand()


@pytest.mark.parametrize("task", ALL_TASKS)
def test_expert_succeeds(env_cache, task):
    env, expert = env_cache(task)
    obs, info = env.reset(seed=7)
    expert.reset(seed=7)
    for _ in range(env.max_steps):
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    assert info["success"] and reward == 1.0
    assert env.task.in_bowl(env.data) and not info["object_in_hand"]


def test_invalid_actions(env_cache):
    env, _ = env_cache("tight_shaft")
    env.reset(seed=0)
    state = env.data.qpos.copy()
    for bad in ([np.nan] * 7, [0, 0, np.inf, 0, 0, 0, 0]):
        with pytest.raises(ValueError, match="finite"):
            env.step(np.array(bad))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(6))
    for unreal in (np.full(7, 0.1 + 2j), np.array(["0.1"] * 7), np.array([None] * 7)):
        with pytest.raises(ValueError, match="real numbers"):  # issue 11: complex was cast
            env.step(unreal)
    np.testing.assert_array_equal(env.data.qpos, state)  # nothing was simulated


def test_out_of_range_actions_are_clipped():
    def final_state(action):
        env = make_env("tight_shaft", seed=0)
        env.reset()
        obs, *_ = env.step(action)
        env.close()
        return obs[keys.STATE]

    huge = np.array([5.0, -5.0, 5.0, 9.0, -9.0, 9.0, 7.0])
    clipped = np.array([0.03, -0.03, 0.03, 0.2, -0.2, 0.2, 1.0], dtype=np.float32)
    np.testing.assert_array_equal(final_state(huge), final_state(clipped))


def test_unknown_names_are_rejected():
    with pytest.raises(ValueError, match="task"):
        make_env("no_such_task")
    with pytest.raises(ValueError, match="condition"):
        make_env("tight_shaft", condition="fog")
    with pytest.raises(ValueError, match="in-box"):
        make_env("tight_shaft", condition="human_disturbance")
    with pytest.raises(ValueError, match="position_steps"):
        make_env("tight_shaft", position_steps="joint")


@pytest.mark.parametrize("origin", ["target", "hand"])
def test_a_position_step_starts_from_the_target_or_the_hand(origin):
    env = make_env("press_clip", image_size=32, position_steps=origin)
    try:
        env.reset(seed=0)
        hand = env.unwrapped.ee_pos()
        env.unwrapped.target_pos = hand + np.array([0.01, 0.0, 0.0])  # leading by 1 cm
        env.step(np.array([0.0, 0.002, 0.0, 0.0, 0.0, 0.0, 0.0]))
        lead = env.unwrapped.target_pos - hand
    finally:
        env.close()
    expected = [0.01, 0.002, 0.0] if origin == "target" else [0.0, 0.002, 0.0]
    np.testing.assert_allclose(lead, expected, atol=1e-9)


def _pushed_lead(origin: str) -> float:
    """The target's horizontal lead over the hand (m) after the expert grasps the locked
    shaft rotation's object and then 10 steps of 3 mm sideways, squeezing."""
    env = make_env("shaft_rotation", image_size=32, position_steps=origin)
    expert = make_demonstrator(env)
    try:
        obs, _ = env.reset(seed=0)
        expert.reset(seed=0)
        while expert.phase != "extract":
            obs, *_ = env.step(expert.act(obs))
        for _ in range(10):
            env.step(np.array([0.003, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
        assert env.object_in_hand() and not env.task.unlocked(env.data)
        return float(np.linalg.norm((env.target_pos - env.ee_pos())[:2]))
    finally:
        env.close()


def test_steps_from_the_hand_do_not_wind_up_against_a_locked_object():
    assert _pushed_lead("target") > 0.015  # the steps added up: the hand could not follow
    assert _pushed_lead("hand") < 0.004  # one step ahead, at most


@pytest.mark.parametrize("task", ALL_TASKS)
def test_the_expert_succeeds_stepping_from_the_hand(task):
    env = make_env(task, image_size=32, position_steps="hand")
    expert = make_demonstrator(env)
    try:
        obs, info = env.reset(seed=7)
        expert.reset(seed=7)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            done = terminated or truncated
        assert info["success"]
    finally:
        env.close()


def test_point_cloud_observation():
    env = make_env("in_box", seed=0, point_cloud=True)
    obs, _ = env.reset()
    cloud = obs[keys.POINT_CLOUD]
    assert cloud.shape == (512, 3) and cloud.dtype == np.float32
    assert np.all(cloud[:, 2] > 0.0) and np.all(cloud[:, 0] > 0.2)
    assert len(np.unique(cloud, axis=0)) > 400  # spread, not repeated points
    assert env.observation_space.contains(obs)
    frame = env.render()  # the video frame, detailed meshes
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 10
    env.close()


def test_privileged_observation_is_the_object_pose_and_only_when_asked():
    plain = make_env("in_box", seed=2, image_size=32)
    assert keys.ENVIRONMENT_STATE not in plain.reset()[0]
    env = make_env("in_box", seed=2, image_size=32, privileged=True)
    obs, _ = env.reset()
    assert env.observation_space.contains(obs)
    pose = obs[keys.ENVIRONMENT_STATE]
    np.testing.assert_allclose(pose[:3], env.task.object_pos(env.data), atol=1e-6)
    # in-box objects lie with a random yaw: the rotation's first column is (cos, sin, 0)
    assert abs(np.hypot(pose[3], pose[4]) - 1.0) < 1e-5 and abs(pose[5]) < 1e-5
    for _ in range(3):
        obs, *_ = env.step(np.zeros(7, np.float32))
    np.testing.assert_allclose(obs[keys.ENVIRONMENT_STATE][:3], env.task.object_pos(env.data))
    plain.close()
    env.close()


def test_registered_gymnasium_ids():
    env = gym.make("TacVLA/TightShaft-v0", seed=0)
    assert env.unwrapped.task.name == "tight_shaft"
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(make_demonstrator(env).act(obs))
    assert keys.TACTILE in obs
    assert {"TacVLA/InBox-v0", "TacVLA/PressClip-v0"} <= set(gym.registry)
    env.close()


def test_in_box_front_camera_cannot_see_inside(env_cache):
    import mujoco

    env, _ = env_cache("in_box")
    env.reset(seed=0)
    seen = env._image("front_camera")
    env.task.disturb(env.model, env.data, np.random.default_rng(0))  # move it in the box
    mujoco.mj_forward(env.model, env.data)
    np.testing.assert_array_equal(env._image("front_camera"), seen)
    env.task.set_object_pose(env.data, [0.6, 0.15, 0.02], [1, 0, 0, 0])  # on the open table
    mujoco.mj_forward(env.model, env.data)
    assert np.abs(env._image("front_camera").astype(int) - seen).sum() > 1000  # now seen
    wrist = env._observation()[keys.WRIST_IMAGE]
    assert wrist.mean() < 0.5 * env._image("wrist_camera").mean()  # and the wrist is dim


def test_tasks_are_the_task_facts():
    """`TASKS` lists exactly the light task table, in its order, and each class carries its
    facts and a demonstrator: reports label tasks from the table without importing MuJoCo."""
    assert tuple(TASKS) == TASK_IDS
    for task_id, task in TASKS.items():
        assert task.facts is TASK_FACTS[task_id]
        assert issubclass(task.demonstrator, Demonstrator)
        assert task.name == task().name == task_id
        assert task.prompt == task().prompt == TASK_FACTS[task_id].prompt


@pytest.mark.parametrize(("chosen", "expected"), [(None, "egl"), ("osmesa", "osmesa")])
def test_importing_the_sim_sets_the_gl_backend_and_registers_the_tasks(chosen, expected):
    code = (
        "import os, sys, gymnasium, tacvla.sim.env; "
        "from tacvla.sim.env import gym_id; from tacvla.sim import TASKS; "
        f"assert os.environ['MUJOCO_GL'] == {expected!r}, os.environ['MUJOCO_GL']; "
        "assert all(gym_id(t) in gymnasium.registry for t in TASKS)"
    )
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    if chosen is not None:
        env["MUJOCO_GL"] = chosen
    subprocess.run([sys.executable, "-c", code], check=True, env=env)

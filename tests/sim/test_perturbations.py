import numpy as np
from conftest import run_until

from tacvla import keys
from tacvla.sim import CONDITIONS


def test_conditions_exported():
    assert {"nominal", "block_camera", "human_disturbance", "dim_light"} <= set(CONDITIONS)


def test_block_camera_blanks_the_front_view(env_cache):
    env, _ = env_cache("slide_pull", "block_camera")
    obs, _ = env.reset(seed=0)
    assert obs[keys.FRONT_IMAGE].max() > 0
    start = CONDITIONS["block_camera"].block_front_from_step
    for step in range(1, start + 3):
        obs, *_ = env.step(np.zeros(7))
        blanked = not obs[keys.FRONT_IMAGE].any()
        assert blanked == (step >= start)
        assert obs[keys.WRIST_IMAGE].max() > 0


def test_block_camera_blocks_the_point_cloud_too():
    # DP3's cloud is the front camera's depth: a blocked camera must not still see in 3D.
    from tacvla.sim import make_env

    env = make_env("slide_pull", condition="block_camera", point_cloud=True, image_size=64)
    obs, _ = env.reset(seed=0)
    assert np.abs(obs[keys.POINT_CLOUD]).sum() > 0
    start = CONDITIONS["block_camera"].block_front_from_step
    for step in range(1, start + 2):
        obs, *_ = env.step(np.zeros(7))
        assert (not obs[keys.POINT_CLOUD].any()) == (step >= start)
    env.close()


def test_dim_light_darkens_images(env_cache):
    bright, _ = env_cache("tight_shaft")
    dim, _ = env_cache("tight_shaft", "dim_light")
    a, _ = bright.reset(seed=0)
    b, _ = dim.reset(seed=0)
    assert b[keys.FRONT_IMAGE].mean() < 0.7 * a[keys.FRONT_IMAGE].mean()


def test_human_disturbance_moves_the_object_once(env_cache):
    env, expert = env_cache("in_box", "human_disturbance")
    obs = run_until(env, expert, "lift", seed=1)
    before = env.task.object_pos(env.data)
    for _ in range(4):
        obs, *_ = env.step(expert.act(obs))
        if env.disturbed:
            break
    assert env.disturbed
    after = env.task.object_pos(env.data)
    assert np.linalg.norm(after[:2] - before[:2]) > 0.03
    assert not env.object_in_hand()
    # the expert re-explores and re-grasps, so re-grasp demonstrations exist
    info = {}
    for _ in range(env.max_steps - env.step_count):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    assert info["success"]

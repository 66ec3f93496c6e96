import numpy as np
import pytest
from conftest import run_until

from tacvla import keys
from tacvla.contact_rule import SIM_PAD
from tacvla.sim import scene
from tacvla.sim.tactile_pad import (
    ADC_MAX,
    SensorConfig,
    TactilePad,
    spread_force,
    taxel_centres,
)


def test_taxel_layout_covers_the_pad():
    centres = taxel_centres()
    assert centres.shape == (*keys.TACTILE_SHAPE, 2)
    half_x, _, half_z = scene.PAD_HALF_SIZE
    assert np.all(np.abs(centres[..., 0]) < half_x)
    assert np.all(np.abs(centres[..., 1]) < half_z)
    assert centres[0, 0, 1] > centres[-1, 0, 1]  # row 0 at the fingertip (+z)


def test_spread_conserves_force_and_lights_a_patch():
    points = np.array([[0.0, 0.0], [0.008, 0.019]])  # centre and a corner
    forces = np.array([3.0, 1.5])
    spread = spread_force(points, forces, sigma=0.0025)
    assert spread.sum() == pytest.approx(4.5)
    assert np.count_nonzero(spread > 0.05) >= 6
    assert spread.argmax() != spread.size - 1  # the larger force dominates


def test_corner_contacts_fill_the_patch_between_them():
    corners = np.array([[-0.006, -0.01], [0.006, -0.01], [-0.006, 0.01], [0.006, 0.01]])
    spread = spread_force(corners, np.full(4, 2.0), sigma=0.0025)
    assert spread.sum() == pytest.approx(8.0)
    assert spread[7, 3] > 0.5 * spread.max()  # the middle of the patch presses too
    assert spread[0, 0] < 1e-3 and spread[14, 7] < 1e-3  # outside it stays quiet


def test_sensor_model_saturates_and_quantizes(env_cache):
    env, _ = env_cache("tight_shaft")
    pad = TactilePad(env.model, SensorConfig(noise_std=0.0, drift_std=0.0))
    pad.reset(np.random.default_rng(0))
    raw = pad._raw(np.full(keys.TACTILE_SHAPE, 100.0))
    assert raw.max() == ADC_MAX
    assert np.allclose(raw, np.round(raw))


def test_free_space_reads_zero(env_cache):
    env, _ = env_cache("tight_shaft")
    obs, _ = env.reset(seed=1)
    for _ in range(5):
        obs, *_ = env.step(np.zeros(7))
        assert not SIM_PAD.contact(obs[keys.TACTILE])
        assert obs[keys.TACTILE].max() < SIM_PAD.threshold


def test_grasp_force_matches_mujoco_and_the_finger_servo(env_cache):
    env, expert = env_cache("tight_shaft")
    obs = run_until(env, expert, "extract")
    assert SIM_PAD.contact(obs[keys.TACTILE])
    assert np.count_nonzero(obs[keys.TACTILE] > SIM_PAD.threshold) >= 6
    total = env.pad.force_map(env.data).sum()
    # MuJoCo's own contact normal forces on the pad geom
    wrench, expected = np.zeros(6), 0.0
    for i in range(env.data.ncon):
        contact = env.data.contact[i]
        if env.pad.geom_id in (contact.geom1, contact.geom2):
            mujoco_contact_force(env, i, wrench)
            expected += wrench[0]
    assert total == pytest.approx(expected, rel=1e-6)
    # and, independently, static balance with the finger's position servo
    servo = abs(env.data.actuator_force[env.controller.finger_act[0]])
    assert total == pytest.approx(servo, rel=0.2)


def mujoco_contact_force(env, index, out):
    import mujoco

    mujoco.mj_contactForce(env.model, env.data, index, out)


def test_dead_taxels_and_drift_faults(env_cache):
    env, _ = env_cache("tight_shaft")
    dead = TactilePad(env.model, SensorConfig(dead_fraction=1.0))
    dead.reset(np.random.default_rng(0))
    assert dead._raw(np.ones(keys.TACTILE_SHAPE)).max() < 40  # only baseline + noise
    drifting = TactilePad(env.model, SensorConfig(drift_rate=0.5))
    drifting.reset(np.random.default_rng(0))
    env.reset(seed=0)
    frames = [drifting.read(env.data) for _ in range(60)]
    assert frames[0].max() < SIM_PAD.threshold
    assert SIM_PAD.contact(frames[-1])  # an uncorrected drift eventually fakes contact

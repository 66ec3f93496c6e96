"""The probes' helpers (`benchmarks/diagnosis_probes.py`): the pose error summary must tell a
reading that follows the arm from one that reads the object, and the sampler swap must
change how a diffusion baseline samples without touching its weights; the grasp offset
is read where the gripper first closes."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import benchmark_scripts
from tacvla import keys


def test_a_reading_that_follows_the_gripper_correlates_with_its_offset():
    probes = benchmark_scripts.load("diagnosis_probes")
    generator = torch.Generator().manual_seed(0)
    truth = torch.rand(200, 9, generator=generator) * 0.1  # m
    gripper = torch.rand(200, 3, generator=generator) * 0.1
    follows_arm = truth.clone()
    follows_arm[:, :3] = gripper
    arm = probes._pose_errors(follows_arm, truth, gripper)
    assert all(c > 0.99 for c in arm["error_vs_gripper_offset_corr_xyz"])
    assert arm["within_1cm_xy"] < 0.1

    reads_object = truth + 0.001 * torch.randn(200, 9, generator=generator)
    good = probes._pose_errors(reads_object, truth, gripper)
    assert all(abs(c) < 0.3 for c in good["error_vs_gripper_offset_corr_xyz"])
    assert good["within_1cm_xy"] == 1.0 and max(good["rmse_cm_xyz"]) < 0.2
    assert good["truth_std_cm_xyz"] == [round(float(v) * 100, 2) for v in truth[:, :3].std(0)]


def test_a_sampler_swap_changes_the_denoising_steps_not_the_weights():
    sys.path.insert(0, str(Path(__file__).parent / "baselines"))
    from baseline_fakes import build_tiny, fake_batch

    probes = benchmark_scripts.load("diagnosis_probes")
    model = build_tiny("diffusion_policy").eval()
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    calls = []
    model.head.unet.register_forward_hook(lambda *_: calls.append(1))
    probes.with_sampler(model, "ddim:3")
    model.sample_actions(fake_batch(1), torch.Generator().manual_seed(0))
    assert len(calls) == 3 and type(model.head.scheduler).__name__ == "DDIMScheduler"
    probes.with_sampler(model, "ddpm:5")
    model.sample_actions(fake_batch(1), torch.Generator().manual_seed(0))
    assert len(calls) == 3 + 5 and type(model.head.scheduler).__name__ == "DDPMScheduler"
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in weights.items())


def test_the_grasp_offset_is_read_at_the_first_closing_command():
    probes = benchmark_scripts.load("diagnosis_probes")
    state = np.zeros((4, 17), np.float32)
    state[:, 0] = [0.50, 0.51, 0.52, 0.53]  # the gripper moves in x
    environment = np.zeros((4, 9), np.float32)
    environment[:, 0] = 0.50  # the object stays at x = 0.5
    action = np.zeros((4, 7), np.float32)
    action[:, 6] = [0.0, 0.5, 0.6, 1.0]  # 0.5 is still in the "between" bin: not closing
    episode = {keys.STATE: state, keys.ENVIRONMENT_STATE: environment, keys.ACTION: action}
    assert probes.first_grasp_offset(episode) == pytest.approx(20.0, abs=1e-3)
    action[:, 6] = 0.0
    assert probes.first_grasp_offset(episode) is None


def test_the_localization_readout_tells_informative_inputs_from_uninformative_ones():
    probes = benchmark_scripts.load("diagnosis_probes")
    rng = np.random.default_rng(0)

    def frames(episodes: int, per_episode: int) -> dict[str, np.ndarray]:
        count = episodes * per_episode
        return {
            "target": rng.uniform(-0.05, 0.05, (count, 3)),  # m
            "episode": np.repeat(np.arange(episodes), per_episode),
        }

    train, held = frames(40, 10), frames(10, 10)
    mixing = rng.standard_normal((3, 50))

    def shows(split: dict[str, np.ndarray]) -> np.ndarray:  # the offset, linearly mixed
        return split["target"] @ mixing + 1e-4 * rng.standard_normal((len(split["target"]), 50))

    good = probes._readout(shows(train), train, shows(held), held)
    assert good["median_cm"] < 0.1 and good["within_1cm"] == 1.0
    assert good["first_frames_within_1cm"] == 1.0
    blind = probes._readout(
        rng.standard_normal((400, 50)), train, rng.standard_normal((100, 50)), held
    )
    assert blind["median_cm"] > 3 and blind["within_1cm"] < 0.2


def test_codec_frames_carry_the_recorders_artefacts_and_nothing_else(tmp_path):
    probes = benchmark_scripts.load("diagnosis_probes")
    rng = np.random.default_rng(0)

    class Env:
        contact_rule = "the env's own"

        def reset(self, seed=None):
            self.frame = rng.integers(0, 256, (16, 16, 3), np.uint8)
            obs = {keys.FRONT_IMAGE: self.frame, keys.WRIST_IMAGE: self.frame.copy()}
            return {**obs, keys.STATE: np.arange(3.0)}, {"success": False}

    env = probes._CodecFrames(Env(), tmp_path / "frame.mp4")
    obs, info = env.reset(seed=1)
    assert env.contact_rule == "the env's own" and info == {"success": False}
    np.testing.assert_array_equal(obs[keys.STATE], np.arange(3.0))
    for key in (keys.FRONT_IMAGE, keys.WRIST_IMAGE):
        assert obs[key].shape == (16, 16, 3) and obs[key].dtype == np.uint8
        gap = np.abs(obs[key].astype(int) - env.env.frame).mean()
        assert 1 < gap < 100  # coded: changed, yet the same picture


def test_the_controller_lag_is_large_while_the_expert_moves_and_small_while_it_grasps():
    probes = benchmark_scripts.load("diagnosis_probes")
    lag = probes.controller_lag(probes.Args(replay_episodes=1), "slide_pull")
    assert {"approach", "descend", "grasp"} <= set(lag)
    assert sum(row["steps"] for row in lag.values()) > 40  # one whole demonstration
    # the target leads the moving arm by millimetres and settles on it once the arm waits
    assert lag["approach"]["median_mm"] > 3.0
    assert lag["grasp"]["median_mm"] < lag["descend"]["median_mm"]

"""Training reads the contact rule its datasets record, so the model gates as the pad did."""

import logging

import numpy as np
import pytest

from tacvla import keys
from tacvla.contact_rule import SIM_PAD, VITAC_PAD, ContactRule
from tacvla.data.collect import dataset_info
from tacvla.train import TrainConfig, with_datasets_contact_rule


def _config(*overrides: str) -> TrainConfig:
    return TrainConfig(method="tacvla", model_override=overrides)


def test_the_datasets_rule_becomes_the_models():
    infos = {"a": dataset_info(SIM_PAD), "b": dataset_info(SIM_PAD)}
    config = with_datasets_contact_rule(_config("max_state_dim=32"), infos)
    overrides = config.parsed_overrides()
    assert overrides["max_state_dim"] == 32
    assert (
        ContactRule(overrides["tactile.contact_threshold"], overrides["tactile.contact_min_count"])
        == SIM_PAD
    )


def test_datasets_that_disagree_are_refused_unless_the_user_sets_the_rule():
    infos = {"sim": dataset_info(SIM_PAD), "robot": dataset_info(VITAC_PAD)}
    with pytest.raises(ValueError, match=r"different contact rules.*sim: more than 2 taxels"):
        with_datasets_contact_rule(_config(), infos)
    mine = _config("tactile.contact_threshold=9.0")
    assert with_datasets_contact_rule(mine, infos) == mine  # the user's rule wins


def test_datasets_without_a_rule_keep_the_config_default_with_one_warning(caplog):
    with caplog.at_level(logging.WARNING):
        config = with_datasets_contact_rule(_config(), {"old": {"fps": 10}})
    assert config == _config()
    assert len(caplog.records) == 1 and "old record no contact rule" in caplog.text


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_trained_gate_agrees_with_the_sim_frame_by_frame(tmp_path):
    """On episodes `tacvla collect` recorded, the detector of a TacVLA model trained the way
    the benchmark trains it closes exactly where the simulator's own rule does."""
    pytest.importorskip("tacvla.sim")  # sets MUJOCO_GL before mujoco loads a GL backend
    from tacvla.benchmark import MODEL_OVERRIDES
    from tacvla.data.collect import CollectConfig, collect
    from tacvla.data.lerobot_v3 import LeRobotV3Dataset
    from tacvla.methods import load_exported
    from tacvla.sim import make_env
    from tacvla.train import train_on_datasets

    # Demo seeds whose episodes hold frames where the two pads' rules disagree (light
    # touches while the grasp closes): 5 frames of tight_shaft seed 3, 1 of press_clip seed 1.
    roots = {task: tmp_path / task for task in ("tight_shaft", "press_clip")}
    for (task, root), seed in zip(roots.items(), (3, 1), strict=True):
        collect(CollectConfig(task=task, episodes=1, out=root, image_size=32, seed_start=seed))
    result = train_on_datasets(
        TrainConfig(
            method="tacvla",
            model_override=MODEL_OVERRIDES["tacvla"],
            datasets=tuple(str(root) for root in roots.values()),
            output_dir=str(tmp_path / "train"),
            steps=1,
            batch_size=2,
            warmup_steps=1,
            save_every=1,
        )
    )
    _, model = load_exported(result.policy_dir)
    assert model.config.tactile.contact_rule == SIM_PAD  # the exported config holds it

    import torch

    env = make_env("tight_shaft", image_size=32)  # the simulated pad, the same in every task
    for root in roots.values():
        tactile = LeRobotV3Dataset(root).frames()[keys.TACTILE]  # (N, 15, 8)
        gate, _ = model.contact_detector(torch.from_numpy(np.ascontiguousarray(tactile)))
        sim_flag = env.contact_rule.contact(tactile)
        np.testing.assert_array_equal(gate.numpy(), sim_flag, err_msg=str(root))
        assert sim_flag.any() and not sim_flag.all()
        # The test can fail: the old model default (the real pad's 20 / 3) disagrees here.
        assert (VITAC_PAD.contact(tactile) != sim_flag).any()
    env.close()

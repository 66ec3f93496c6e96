"""A policy records where its demonstrations' position actions start, so that it is
evaluated stepping as they did (`tacvla eval` reads it back)."""

import pytest
from train_fakes import REAL_METHOD_OVERRIDES, write_tiny_dataset

from tacvla.contact_rule import SIM_PAD
from tacvla.data.collect import dataset_info
from tacvla.methods import exported_position_steps
from tacvla.train import TrainConfig, datasets_position_steps, train_on_datasets
from tacvla.train.loop import RAW_POLICY_DIR


@pytest.mark.parametrize("method", sorted(REAL_METHOD_OVERRIDES))
def test_the_exported_policy_records_its_datasets_origin(tmp_path, method):
    root = write_tiny_dataset(
        tmp_path / "hand", extra_info=dataset_info(SIM_PAD, position_steps="hand")
    )
    result = train_on_datasets(
        TrainConfig(
            method=method,
            model_override=REAL_METHOD_OVERRIDES[method],
            datasets=(str(root),),
            output_dir=str(tmp_path / "train"),
            steps=1,
            batch_size=2,
            warmup_steps=1,
            ema_decay=0.5,
        )
    )
    assert exported_position_steps(result.policy_dir) == "hand"
    assert exported_position_steps(result.output_dir / RAW_POLICY_DIR) == "hand"


def test_datasets_record_the_target_unless_they_say_otherwise_and_never_both():
    assert datasets_position_steps({"old": {"fps": 10}}) == "target"
    assert datasets_position_steps({"a": dataset_info(SIM_PAD)}) == "target"
    hand = dataset_info(SIM_PAD, position_steps="hand")
    assert datasets_position_steps({"a": hand, "b": hand}) == "hand"
    with pytest.raises(
        ValueError, match=r"different places \(a: from the target; b: from the hand"
    ):
        datasets_position_steps({"a": dataset_info(SIM_PAD), "b": hand})

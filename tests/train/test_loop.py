import itertools
import json
import math
import shutil

import pytest
import torch
from train_fakes import FAKE_STATS, FakeDataset, collate, fake_method

from tacvla.checkpoint import load_checkpoint
from tacvla.train import TrainConfig, train
from tacvla.train.config import learning_rate
from tacvla.train.loop import RAW_POLICY_DIR, export_raw_weights
from tacvla.train.metrics import read_metrics
from tacvla.train.state import WeightEMA, optimizer_from_tensors, optimizer_to_tensors


class CrashingDataset(FakeDataset):
    """Raises after `crash_after` item reads, like a run killed mid-epoch."""

    def __init__(self, crash_after: int):
        super().__init__()
        self.reads, self.crash_after = 0, crash_after

    def __getitem__(self, i):
        self.reads += 1
        if self.reads > self.crash_after:
            raise RuntimeError("killed")
        return super().__getitem__(i)


def _config(tmp_path, name, **kw):
    base = dict(
        method="fake",
        output_dir=str(tmp_path / name),
        steps=12,
        batch_size=8,
        warmup_steps=3,
        save_every=4,
        log_every=1,
        seed=3,
    )
    return TrainConfig(**{**base, **kw})


def _losses(tmp_path, name):
    return [(r["step"], r["loss"]) for r in read_metrics(tmp_path / name / "metrics.jsonl")]


# A fixed EMA (the TacVLA family) and Diffusion Policy's warm-up EMA, whose decay depends on
# the update count the checkpoint must restore.
@pytest.mark.parametrize(("ema_decay", "ema_power"), [(0.9, None), (0.9999, 0.75)])
def test_resume_after_a_crash_matches_an_uninterrupted_run_bit_for_bit(
    tmp_path, ema_decay, ema_power
):
    method = fake_method(ema_decay=ema_decay, ema_power=ema_power)
    full = train(_config(tmp_path, "full"), FakeDataset(), collate, FAKE_STATS, method)
    assert full.step == 12 and full.policy_dir is not None

    # 40 samples / batch 8 = 5 batches per epoch; the crash lands in step 7 (epoch 1), three
    # steps after the step-4 checkpoint, so the resume must rewind data order and metrics.
    with pytest.raises(RuntimeError, match="killed"):
        train(
            _config(tmp_path, "cut"),
            CrashingDataset(crash_after=6 * 8 + 3),
            collate,
            FAKE_STATS,
            method,
        )
    assert [s for s, _ in _losses(tmp_path, "cut")] == [1, 2, 3, 4, 5, 6]
    resumed = train(
        _config(tmp_path, "cut", resume=True), FakeDataset(), collate, FAKE_STATS, method
    )

    assert resumed.step == 12
    assert _losses(tmp_path, "cut") == _losses(tmp_path, "full")
    for sub in ("checkpoints/last", "policy"):
        a, _ = load_checkpoint(tmp_path / "full" / sub)
        b, _ = load_checkpoint(tmp_path / "cut" / sub)
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a), sub
    assert (tmp_path / "cut" / "loss_curve.png").stat().st_size > 0


def test_export_holds_the_ema_weights_and_the_checkpoint_the_raw_ones(tmp_path):
    train(_config(tmp_path, "r"), FakeDataset(), collate, FAKE_STATS, fake_method(ema_decay=0.5))
    raw, _ = load_checkpoint(tmp_path / "r" / "checkpoints/last")
    exported, _ = load_checkpoint(tmp_path / "r" / "policy")
    assert not torch.equal(raw["net.0.weight"], exported["net.0.weight"])
    assert torch.equal(raw["state_mean"], exported["state_mean"])
    tag = {"method": "fake", "position_steps": "target"}  # what train() is told by default
    assert json.loads((tmp_path / "r" / "policy" / "method.json").read_text()) == tag
    # beside the average, the same run's raw final weights
    beside, _ = load_checkpoint(tmp_path / "r" / RAW_POLICY_DIR)
    assert beside.keys() == raw.keys() and all(torch.equal(beside[k], raw[k]) for k in raw)
    assert json.loads((tmp_path / "r" / RAW_POLICY_DIR / "method.json").read_text()) == tag


def test_a_run_that_finished_before_the_raw_export_gets_it_from_its_last_checkpoint(
    tmp_path, monkeypatch
):
    from tacvla import methods

    method = fake_method(ema_decay=0.5)
    monkeypatch.setitem(methods._REGISTRY, method.name, method)  # load_exported reads its tag
    train(_config(tmp_path, "r"), FakeDataset(), collate, FAKE_STATS, method)
    written = (tmp_path / "r" / RAW_POLICY_DIR / "model.safetensors").read_bytes()
    shutil.rmtree(tmp_path / "r" / RAW_POLICY_DIR)
    assert export_raw_weights(tmp_path / "r") == tmp_path / "r" / RAW_POLICY_DIR
    assert (tmp_path / "r" / RAW_POLICY_DIR / "model.safetensors").read_bytes() == written
    # without an EMA the export is the raw weights already: no second folder
    train(_config(tmp_path, "plain"), FakeDataset(), collate, FAKE_STATS, fake_method())
    assert not (tmp_path / "plain" / RAW_POLICY_DIR).exists()


def test_the_warm_up_ema_follows_diffusion_policys_schedule_up_to_its_cap():
    model = torch.nn.Linear(1, 1, bias=False)
    ema = WeightEMA(model, decay=0.9999, power=0.75)
    decays = []
    for _ in range(4):
        decays.append(ema.current_decay())
        ema.update(model)
    assert decays == [0.0, 1 - 2**-0.75, 1 - 3**-0.75, 1 - 4**-0.75]
    ema.updates = 10**9
    assert ema.current_decay() == 0.9999
    assert WeightEMA(model, decay=0.995).current_decay() == 0.995


def test_training_reduces_the_loss(tmp_path):
    method = fake_method(noisy=False)
    config = _config(tmp_path, "fit", steps=150, save_every=1000, log_every=10)
    train(config, FakeDataset(n=16), collate, FAKE_STATS, method)
    losses = [loss for _, loss in _losses(tmp_path, "fit")]
    assert losses[-1] < 0.5 * losses[0]


def test_stop_after_leaves_a_resumable_run_without_export(tmp_path):
    result = train(
        _config(tmp_path, "s", stop_after=5), FakeDataset(), collate, FAKE_STATS, fake_method()
    )
    assert result.step == 5 and result.policy_dir is None
    assert not (tmp_path / "s" / "policy").exists()
    trainer = json.loads((tmp_path / "s" / "checkpoints/last/trainer.json").read_text())
    assert (trainer["step"], trainer["epoch"], trainer["batch_in_epoch"]) == (
        5,
        0,
        5,
    )  # end of epoch 0: 5 batches of 8


def test_learning_rate_warms_up_then_decays_to_the_floor():
    rates = [learning_rate(s, 1.0, 10, 100, 0.1) for s in range(100)]
    assert all(a < b for a, b in itertools.pairwise(rates[:11]))
    assert rates[10] == pytest.approx(1.0)
    assert all(a >= b for a, b in itertools.pairwise(rates[10:]))
    assert learning_rate(100, 1.0, 10, 100, 0.1) == pytest.approx(0.1)
    assert rates[55] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))


def test_optimizer_state_round_trips_through_tensors():
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=0.1)
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    tensors, groups = optimizer_to_tensors(opt)
    fresh = torch.optim.AdamW(torch.nn.Linear(3, 2).parameters(), lr=0.5)
    fresh.load_state_dict(optimizer_from_tensors(tensors, json.loads(json.dumps(groups))))
    for a, b in zip(opt.state.values(), fresh.state.values(), strict=True):
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert fresh.param_groups[0]["lr"] == 0.1


def test_bad_override_and_batch_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="KEY=VALUE"):
        TrainConfig(model_override=("width",)).parsed_overrides()
    assert TrainConfig(model_override=("width=64", "name=x")).parsed_overrides() == {
        "width": 64,
        "name": "x",
    }
    with pytest.raises(ValueError, match="fewer than one batch"):
        train(
            _config(tmp_path, "b", batch_size=64), FakeDataset(), collate, FAKE_STATS, fake_method()
        )

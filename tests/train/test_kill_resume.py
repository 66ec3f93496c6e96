"""`kill -9` during `tacvla train`, checkpoint writes included: `--resume` continues from the
last complete checkpoint and reproduces the uninterrupted run; a damaged `checkpoints/last`
is named in one line."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from train_fakes import FAKE_STATS, FakeDataset, collate, fake_method

from tacvla.checkpoint import WEIGHTS_FILE, CheckpointError, load_checkpoint
from tacvla.train import TrainConfig, train
from tacvla.train.loop import CHECKPOINT_DIR
from tacvla.train.metrics import read_metrics

pytestmark = pytest.mark.timeout(120)
STEPS = 40

# Every step saves, so a kill at a random moment often lands inside a checkpoint write.
_TRAINER = textwrap.dedent(
    f"""
    import sys
    sys.path.insert(0, {str(Path(__file__).parent)!r})
    from train_fakes import FAKE_STATS, FakeDataset, collate, fake_method
    from tacvla.train import TrainConfig, train
    train(TrainConfig(method="fake", output_dir=sys.argv[1], steps={STEPS}, batch_size=8,
                      warmup_steps=3, save_every=1, log_every=1, seed=3, resume=True),
          FakeDataset(), collate, FAKE_STATS, fake_method(ema_decay=0.9))
    """
)


def _config(output: Path) -> TrainConfig:
    return TrainConfig(
        method="fake", output_dir=str(output), steps=STEPS, batch_size=8, warmup_steps=3,
        save_every=1, log_every=1, seed=3, resume=True,
    )  # fmt: skip


def _stop_at_step_5(output: Path) -> None:
    config = dataclasses.replace(_config(output), stop_after=5)
    train(config, FakeDataset(), collate, FAKE_STATS, fake_method())


def _losses(output: Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in read_metrics(output / "metrics.jsonl")]


def test_kill_9_at_random_moments_then_resume_matches_an_uninterrupted_run(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    killed = tmp_path / "killed"
    for delay in (0.05, 0.17, 0.31):
        process = subprocess.Popen([sys.executable, "-c", _TRAINER, str(killed)], env=env)
        deadline = time.monotonic() + 60
        while not (killed / CHECKPOINT_DIR).is_dir() and process.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(delay)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=20)
    method = fake_method(ema_decay=0.9)
    resumed = train(_config(killed), FakeDataset(), collate, FAKE_STATS, method)
    whole = train(_config(tmp_path / "whole"), FakeDataset(), collate, FAKE_STATS, method)
    assert resumed.step == whole.step == STEPS
    assert _losses(killed) == _losses(tmp_path / "whole")
    a, _ = load_checkpoint(killed / "policy")
    b, _ = load_checkpoint(tmp_path / "whole" / "policy")
    assert all(torch.equal(a[k], b[k]) for k in b)


def test_kill_between_the_two_renames_keeps_the_previous_checkpoint(tmp_path):
    # What a kill inside save_checkpoint can leave: the previous checkpoint parked as
    # `.last.old`, no `last`, and a half-written staging folder.
    output = tmp_path / "run"
    _stop_at_step_5(output)
    last = output / CHECKPOINT_DIR
    os.replace(last, last.with_name(".last.old"))
    (last.with_name(".last.x1y2")).mkdir()
    metrics = output / "metrics.jsonl"  # a resumed run keeps steps 1-5, a fresh one rewrites
    metrics.write_text(metrics.read_text().replace('"step": 1,', '"step": 1, "marker": 1,'))
    result = train(_config(output), FakeDataset(), collate, FAKE_STATS, fake_method())
    assert result.step == STEPS
    assert read_metrics(metrics)[0].get("marker") == 1 and len(read_metrics(metrics)) == STEPS
    assert sorted(p.name for p in last.parent.iterdir()) == ["last"]


def test_truncated_last_checkpoint_is_named(tmp_path):
    output = tmp_path / "run"
    _stop_at_step_5(output)
    weights = output / CHECKPOINT_DIR / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:20])
    with pytest.raises(CheckpointError, match=r"checkpoints/last/model\.safetensors: 20 bytes"):
        train(_config(output), FakeDataset(), collate, FAKE_STATS, fake_method())


def test_torn_metrics_line_is_skipped(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1, "loss": 0.5}\n{"step": 2, "lo')
    assert read_metrics(path) == [{"step": 1, "loss": 0.5}]

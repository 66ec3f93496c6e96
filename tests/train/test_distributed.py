"""Two CPU workers on gloo must keep identical weights, equal to one worker on the same
global batch (DDP averages the gradients of equal local batches)."""

import os
import socket
from dataclasses import replace

import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file
from train_fakes import FAKE_STATS, FakeDataset, FakeModel, collate, fake_method

from tacvla.train import TrainConfig, train


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train_and_dump(rank: int, world_size: int, port: int, config: TrainConfig, out: str):
    torch.set_num_threads(1)
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        WORLD_SIZE=str(world_size),
        LOCAL_RANK=str(rank),
    )
    built = []

    def build(name, stats, overrides):
        built.append(FakeModel(stats, noisy=False))
        return built[-1]

    method = replace(fake_method(noisy=False), build=build)
    train(config, FakeDataset(), collate, FAKE_STATS, method)
    save_file(built[0].state_dict(), os.path.join(out, f"rank{rank}.safetensors"))


def test_two_gloo_workers_stay_in_sync_and_match_one_worker(tmp_path):
    config = TrainConfig(
        method="fake",
        output_dir=str(tmp_path / "ddp"),
        steps=8,
        batch_size=8,
        warmup_steps=2,
        save_every=4,
        log_every=1,
    )
    mp.spawn(_train_and_dump, args=(2, _free_port(), config, str(tmp_path)), nprocs=2)
    rank0 = load_file(str(tmp_path / "rank0.safetensors"))
    rank1 = load_file(str(tmp_path / "rank1.safetensors"))
    assert all(torch.equal(rank0[k], rank1[k]) for k in rank0)

    single = replace(config, output_dir=str(tmp_path / "single"))
    env = {k: os.environ.pop(k) for k in ("RANK", "WORLD_SIZE") if k in os.environ}
    try:
        result = train(single, FakeDataset(), collate, FAKE_STATS, fake_method(noisy=False))
    finally:
        os.environ.update(env)
    assert result.step == 8
    exported = load_file(str(tmp_path / "single" / "policy" / "model.safetensors"))
    for key in rank0:
        torch.testing.assert_close(rank0[key], exported[key], rtol=1e-5, atol=1e-6)
    torch.manual_seed(config.seed)  # the loop seeds the initial weights the same way
    initial = FakeModel(FAKE_STATS).state_dict()
    assert not torch.allclose(initial["net.0.weight"], rank0["net.0.weight"])

"""Training-only translation of the pad image (`tactile_shift_rows`): each sample's pad moves
by a whole number of rows within the range, zero-filled, it reaches the training loss, and
inference never shifts."""

from __future__ import annotations

import dataclasses

import torch


def _pair(make_model, rows=2):
    """The same weights without and with the shift."""
    plain = make_model()
    shifted = make_model(tactile_shift_rows=rows)
    shifted.load_state_dict(plain.state_dict())
    return plain, shifted


def _one_row_pads(batch_size: int, row: int) -> torch.Tensor:
    pads = torch.zeros(batch_size, 15, 8)
    pads[:, row] = torch.arange(1.0, 9.0)  # a distinct value per column
    return pads


def _shifted(model, make_batch, pads: torch.Tensor) -> torch.Tensor:
    observation = model.make_observation(make_batch(model, batch_size=len(pads)))
    torch.manual_seed(0)
    return model._shifted_tactile(dataclasses.replace(observation, tactile=pads)).tactile


def test_each_pad_moves_whole_rows_within_the_range(make_model, make_batch):
    _, shifted = _pair(make_model, rows=2)
    landed = []
    for pad in _shifted(shifted, make_batch, _one_row_pads(64, row=7)):
        rows = torch.nonzero(pad.sum(1)).flatten().tolist()
        assert len(rows) == 1  # still one row, whole
        assert torch.equal(pad[rows[0]], torch.arange(1.0, 9.0))
        landed.append(rows[0] - 7)
    assert set(landed) == {-2, -1, 0, 1, 2}  # every shift in range is drawn, none outside


def test_rows_shifted_off_the_pad_are_dropped_not_wrapped(make_model, make_batch):
    _, shifted = _pair(make_model, rows=2)
    moved = _shifted(shifted, make_batch, _one_row_pads(64, row=0))
    kept = [int(torch.nonzero(pad.sum(1)).flatten()[0]) for pad in moved if pad.any()]
    assert len(kept) < 64 and set(kept) == {0, 1, 2}  # shifted up: gone, never at row 13-14


def test_the_shift_changes_the_training_loss_only(make_model, make_batch):
    plain, shifted = _pair(make_model, rows=3)
    batch = make_batch(plain, touching=True)  # an open gate: the pad reaches the loss
    generator = torch.Generator().manual_seed(1)
    shape = (2, plain.config.action_horizon, plain.config.max_action_dim)
    noise, time = torch.randn(shape, generator=generator), torch.tensor([0.3, 0.8])
    torch.manual_seed(0)
    clean = plain.compute_loss(batch, noise, time)
    losses = []
    for seed in range(4):  # a draw of all-zero shifts is possible; four are not all zero
        torch.manual_seed(seed)
        losses.append(shifted.compute_loss(batch, noise, time))
    assert any(not torch.allclose(loss, clean) for loss in losses)
    start = torch.randn(shape, generator=generator)
    with torch.no_grad():
        expected = plain.sample(plain.make_observation(batch), start).actions
        actual = shifted.sample(shifted.make_observation(batch), start).actions
    assert torch.equal(actual, expected)

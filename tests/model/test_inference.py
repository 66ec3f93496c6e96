"""The ChunkPolicy wrapper: single frames in, chunks out, debouncing, loading."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tacvla import keys
from tacvla.interface import ChunkPolicy
from tacvla.methods import get_method
from tacvla.model import save_pretrained
from tacvla.model.inference import TacVLAChunkPolicy, load_policy, random_policy


def _frame(make_batch, model, touching: bool) -> dict:
    batch = make_batch(model, 1, touching=touching)
    frame = {k: np.asarray(v[0]) for k, v in batch.items() if k not in (keys.PROMPT,)}
    del frame[keys.ACTION], frame[keys.ACTION_IS_PAD]
    frame[keys.PROMPT] = batch[keys.PROMPT][0]
    return frame


def test_infer_returns_an_unnormalized_chunk(make_model, make_batch):
    model = make_model()
    policy = TacVLAChunkPolicy(model)
    assert isinstance(policy, ChunkPolicy)
    meta = policy.metadata
    assert meta["action_horizon"] == model.config.action_horizon
    assert meta["action_dim"] == model.action_dim
    assert meta["observation_spec"][keys.TACTILE]["shape"] == [15, 8]
    assert meta["contact_rule"] == model.config.tactile.contact_rule.as_dict()
    for touching in (False, True):
        frame = _frame(make_batch, model, touching)
        result = policy.infer(frame)
        assert result["actions"].shape == (model.config.action_horizon, model.action_dim)
        assert result["actions"].dtype == np.float32
        assert result["contact"] is touching
        assert result["tactile_activity"] == (16.0 if touching else 0.0)
        # Same noise through the model with the tactile tokens kept (masked or open).
        shape = (1, model.config.action_horizon, model.config.max_action_dim)
        noise = torch.randn(shape, generator=torch.Generator().manual_seed(3))
        fast = policy.infer(frame, noise)["actions"]
        batch = {k: (v if k == keys.PROMPT else np.asarray(v)[None]) for k, v in frame.items()}
        batch[keys.PROMPT] = [frame[keys.PROMPT]]
        slow = model.sample_actions(batch, noise)[0].numpy()
        np.testing.assert_allclose(fast, slow, atol=1e-5)


def test_an_episode_samples_the_same_chunks_whatever_else_drew_random_numbers(
    make_model, make_batch
):
    model = make_model()
    frame = _frame(make_batch, model, touching=True)
    policy = TacVLAChunkPolicy(model, seed=7)
    policy.reset()
    first = [policy.infer(frame)["actions"] for _ in range(2)]
    assert not np.allclose(first[0], first[1])  # the noise moves on within an episode
    torch.manual_seed(123)  # another process's state of the global generator
    torch.randn(5)
    policy.reset()
    again = [policy.infer(frame)["actions"] for _ in range(2)]
    np.testing.assert_array_equal(np.stack(again), np.stack(first))
    other = TacVLAChunkPolicy(model, seed=8)
    other.reset()
    assert not np.allclose(other.infer(frame)["actions"], first[0])


def test_debounced_contact_and_reset(make_model, make_batch):
    model = make_model()
    policy = TacVLAChunkPolicy(model, debounce_on=2)
    touch = _frame(make_batch, model, touching=True)
    assert [policy.infer(touch)["contact"] for _ in range(3)] == [False, True, True]
    policy.reset()
    assert policy.infer(touch)["contact"] is False


def test_prompt_default_and_errors(make_model, make_batch):
    model = make_model()
    frame = _frame(make_batch, model, touching=False)
    del frame[keys.PROMPT]
    with pytest.raises(ValueError, match="prompt: expected a str"):
        TacVLAChunkPolicy(model).infer(frame)
    assert TacVLAChunkPolicy(model, prompt="Pick.").infer(frame)["actions"].shape[0] == 4
    frame[keys.TACTILE] = frame[keys.TACTILE][:5]
    with pytest.raises(ValueError, match=r"observation\.tactile: expected shape"):
        TacVLAChunkPolicy(model, prompt="Pick.").infer(frame)


def test_load_policy_and_random_policy(tmp_path, make_model, make_batch):
    model = make_model()
    save_pretrained(model, tmp_path / "ckpt")
    loaded = load_policy(tmp_path / "ckpt", prompt="Pick.")
    assert loaded.metadata["prompt"] == "Pick."
    frame = _frame(make_batch, model, touching=True)
    expected = TacVLAChunkPolicy(model).infer(frame)["actions"]
    np.testing.assert_array_equal(loaded.infer(frame)["actions"], expected)
    policy = random_policy("tiny", state_dim=model.state_dim, action_dim=3, prompt="Pick.")
    frame.pop(keys.PROMPT)
    assert policy.infer(frame)["actions"].shape == (10, 3)


def test_a_served_policy_publishes_where_its_position_steps_start(tmp_path, make_model):
    get_method("tacvla").export(make_model(), tmp_path / "hand", position_steps="hand")
    assert load_policy(tmp_path / "hand").metadata["position_steps"] == "hand"
    save_pretrained(make_model(), tmp_path / "bare")  # no export's record: not published
    assert "position_steps" not in load_policy(tmp_path / "bare").metadata


@pytest.mark.parametrize("tactile_mode", ["gated", "none"])
def test_a_batch_gives_each_frame_what_it_gets_alone(make_model, make_batch, tactile_mode):
    # The server's micro-batching stacks several robots' frames into one forward pass:
    # with the same noise, every robot must get the chunk it would get on its own, whether
    # its gate is open or closed and however long its prompt.
    model = make_model(tactile_mode=tactile_mode)
    policy = TacVLAChunkPolicy(model)
    frames = [_frame(make_batch, model, touching) for touching in (False, True, False, True)]
    frames[0][keys.PROMPT] = "pick"
    frames[1][keys.PROMPT] = "press the clip and pull the object out, then place it in the bowl"
    frames[2][keys.STATE] = frames[2][keys.STATE] + 0.5
    shape = (len(frames), model.config.action_horizon, model.config.max_action_dim)
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(0))
    together = policy.infer_batch(frames, noise)
    alone = [policy.infer(frame, noise[i : i + 1]) for i, frame in enumerate(frames)]
    for one, other in zip(together, alone, strict=True):
        np.testing.assert_allclose(one["actions"], other["actions"], atol=1e-5, rtol=1e-5)
        assert one["contact"] == other["contact"]
        assert one["tactile_activity"] == other["tactile_activity"]
        assert one.get("gate") == other.get("gate")
    # The frames differ, so the batch really carried four different requests.
    assert not np.allclose(together[0]["actions"], together[1]["actions"], atol=1e-3)
    with pytest.raises(ValueError, match="share keys and shapes"):
        policy.infer_batch([frames[0], {**frames[1], keys.STATE: np.zeros(3, np.float32)}])

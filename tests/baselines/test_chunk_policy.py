import numpy as np
import pytest
import torch
from baseline_fakes import ACTION_DIM, HORIZON, METHODS, build_tiny, fake_frame

from tacvla import keys
from tacvla.baselines import DiffusionChunkPolicy
from tacvla.interface import ChunkPolicy


class _Recorder:
    """Records the batches the wrapper sends to the model."""

    def __init__(self, model):
        self.batches = []
        self._sample = model.sample_actions

    def __call__(self, batch, generator=None):
        self.batches.append({k: v.clone() for k, v in batch.items()})
        return self._sample(batch, generator=generator)


def _policy(method="dp3", **kwargs):
    model = build_tiny(method)
    recorder = _Recorder(model)
    model.sample_actions = recorder
    return DiffusionChunkPolicy(model, **kwargs), recorder


def test_history_repeats_the_first_frame_and_reset_clears_it():
    policy, recorder = _policy()
    first, second, third = fake_frame(0), fake_frame(1), fake_frame(2)
    policy.infer(first)
    policy.infer(second)
    policy.reset()
    policy.infer(third)
    history = [batch[keys.STATE][0].numpy() for batch in recorder.batches]  # (T, S) each
    np.testing.assert_array_equal(history[0], np.stack([first[keys.STATE]] * 2))
    np.testing.assert_array_equal(history[1], np.stack([first[keys.STATE], second[keys.STATE]]))
    np.testing.assert_array_equal(history[2], np.stack([third[keys.STATE]] * 2))


def test_observe_adds_frames_between_inferences():
    policy, recorder = _policy()
    frames = [fake_frame(i) for i in range(4)]
    policy.infer(frames[0])
    for frame in frames[1:3]:
        policy.observe(frame)
    policy.infer(frames[3])
    expected = np.stack([frames[2][keys.STATE], frames[3][keys.STATE]])
    np.testing.assert_array_equal(recorder.batches[-1][keys.STATE][0].numpy(), expected)


@pytest.mark.parametrize("method", METHODS)
def test_infer_result_and_metadata(method):
    policy, _ = _policy(method, execute_steps=6)
    assert isinstance(policy, ChunkPolicy)
    frame = fake_frame()
    frame[keys.TACTILE] = np.zeros(keys.TACTILE_SHAPE, np.float32)
    frame[keys.TACTILE][3:5, 2:5] = 120.0  # 6 taxels pressed
    result = policy.infer(frame)
    assert result["actions"].shape == (HORIZON, ACTION_DIM)
    assert result["actions"].dtype == np.float32
    assert result["contact"] is False
    assert result["tactile_activity"] == 6.0
    meta = policy.metadata
    assert meta["action_horizon"] == HORIZON and meta["execute_steps"] == 6
    assert meta["action_dim"] == ACTION_DIM and meta["prompt"] == frame[keys.PROMPT]
    assert set(meta["observation_spec"]) == set(policy.model.frame_spec())
    assert meta["observation_spec"][keys.TACTILE] == {"shape": [15, 8], "dtype": "float32"}
    assert meta["contact_rule"] == policy.model.config.tactile.contact_rule.as_dict()


def test_reset_makes_an_episode_reproducible():
    policy, _ = _policy("diffusion_policy")
    frame = fake_frame()
    first = policy.infer(frame)["actions"]
    assert not np.array_equal(policy.infer(frame)["actions"], first)  # the noise moved on
    policy.reset()
    np.testing.assert_array_equal(policy.infer(frame)["actions"], first)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        (keys.STATE, np.zeros(3, np.float32), "shape"),
        (keys.TACTILE, np.full(keys.TACTILE_SHAPE, np.nan, np.float32), "NaN"),
        (keys.POINT_CLOUD, None, "missing"),
    ],
)
def test_bad_frames_raise_naming_the_key(key, value, message):
    policy, _ = _policy()
    frame = fake_frame()
    if value is None:
        del frame[key]
    else:
        frame[key] = value
    with pytest.raises(ValueError, match=message) as error:
        policy.infer(frame)
    assert repr(key) in str(error.value)


def test_float_images_are_refused():
    policy, _ = _policy("diffusion_policy")
    frame = fake_frame()
    frame[keys.FRONT_IMAGE] = frame[keys.FRONT_IMAGE].astype(np.float32) / 255
    with pytest.raises(ValueError, match=r"'observation.images.front' must have dtype"):
        policy.infer(frame)


def test_execute_steps_beyond_the_horizon_is_refused():
    with pytest.raises(ValueError, match="execute_steps"):
        DiffusionChunkPolicy(build_tiny("dp3"), execute_steps=HORIZON + 1)


def test_model_on_a_device_receives_tensors_there():
    policy, recorder = _policy()
    policy.infer(fake_frame())
    device = next(policy.model.parameters()).device
    assert all(v.device == device for v in recorder.batches[0].values())
    assert recorder.batches[0][keys.STATE].dtype == torch.float32

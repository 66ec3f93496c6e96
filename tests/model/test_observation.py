"""Bad inputs fail at the boundary with errors that name the key."""

from __future__ import annotations

import pytest
import torch

from tacvla import keys
from tacvla.model.fakes import fake_observation
from tacvla.model.observation import Observation


def _with(obs: Observation, **changes) -> Observation:
    fields = {f: getattr(obs, f) for f in obs.__dataclass_fields__}
    return Observation(**{**fields, **changes})


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"tactile": torch.zeros(2, 8, 15)}, r"observation\.tactile: expected shape \(2, 15, 8\)"),
        ({"tactile": torch.zeros(2, 15, 8).double()}, r"observation\.tactile: expected dtype"),
        ({"state": torch.full((2, 4), float("inf"))}, r"observation\.state: expected finite"),
        ({"contact": torch.ones(2)}, "contact: expected dtype torch.bool"),
        ({"prompt_mask": torch.ones(2, 3, dtype=torch.bool)}, "prompt_mask: expected shape"),
    ],
)  # fmt: skip
def test_observation_rejects_bad_fields(tiny_config, changes, message):
    obs = fake_observation(tiny_config, 2)
    with pytest.raises(ValueError, match=message):
        _with(obs, **changes)


def test_nan_tactile_never_reaches_the_actions(make_model, make_batch):
    model = make_model()
    batch = make_batch(model, 2)
    batch[keys.TACTILE] = batch[keys.TACTILE].clone()
    batch[keys.TACTILE][1, 3, 4] = float("nan")
    with pytest.raises(ValueError, match=r"observation\.tactile: expected finite values, got 1"):
        model.sample_actions(batch)


def test_missing_keys_are_named(make_model, make_batch):
    model = make_model()
    for key in (keys.STATE, keys.TACTILE, keys.PROMPT):
        batch = make_batch(model, 2)
        del batch[key]
        with pytest.raises(ValueError, match=key.replace(".", r"\.") + ": missing"):
            model.sample_actions(batch)
    batch = make_batch(model, 2)
    del batch[keys.ACTION]
    with pytest.raises(ValueError, match="action: missing"):
        model.compute_loss(batch)


def test_missing_camera_becomes_a_masked_zero_image(make_model, make_batch):
    model = make_model()
    batch = make_batch(model, 2)
    del batch[keys.WRIST_IMAGE]
    obs = model.make_observation(batch)
    assert not obs.image_masks[keys.WRIST_CAMERA].any()
    assert obs.image_masks[keys.FRONT_CAMERA].all()
    assert torch.all(obs.images[keys.WRIST_CAMERA] == 0)
    assert torch.isfinite(model.sample(obs).actions).all()


def test_observation_without_a_configured_camera_is_refused(tiny_config):
    obs = fake_observation(tiny_config, 2)
    partial = _with(
        obs,
        images={keys.FRONT_CAMERA: obs.images[keys.FRONT_CAMERA]},
        image_masks={keys.FRONT_CAMERA: obs.image_masks[keys.FRONT_CAMERA]},
    )
    with pytest.raises(ValueError, match=r"observation\.images\.wrist: missing camera"):
        partial.require_cameras(tiny_config.cameras, tiny_config.vision.image_size)


def test_too_long_prompt_and_wrong_shapes_are_refused(make_model, make_batch):
    model = make_model()
    batch = make_batch(model, 2)
    batch[keys.PROMPT] = ["x" * 500] * 2
    with pytest.raises(ValueError, match="max_len"):
        model.sample_actions(batch)
    batch = make_batch(model, 2)
    batch[keys.STATE] = batch[keys.STATE][:, :3]
    with pytest.raises(ValueError, match=r"observation\.state: expected shape \(2, 8\)"):
        model.sample_actions(batch)
    batch = make_batch(model, 2)
    batch[keys.FRONT_IMAGE] = batch[keys.FRONT_IMAGE].float()
    with pytest.raises(ValueError, match=r"observation\.images\.front: expected uint8"):
        model.sample_actions(batch)
    batch = make_batch(model, 2)
    batch[keys.ACTION] = batch[keys.ACTION][:, :2]
    with pytest.raises(ValueError, match=r"action: expected shape"):
        model.compute_loss(batch)

"""Bad input at the model boundary raises ValueError naming the key."""

import pytest
import torch
from baseline_fakes import METHODS, build_tiny, fake_batch, fake_stats

from tacvla import keys
from tacvla.baselines import build_diffusion_policy, build_dp3


def _raises(model, batch, key, message):
    with pytest.raises(ValueError, match=message) as error:
        model.compute_loss(batch)
    assert repr(key) in str(error.value)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("key", [keys.STATE, keys.TACTILE, keys.ACTION, keys.ACTION_IS_PAD])
def test_missing_key(method, key):
    batch = fake_batch()
    del batch[key]
    _raises(build_tiny(method), batch, key, "missing")


@pytest.mark.parametrize(
    ("method", "key"),
    [("diffusion_policy", keys.WRIST_IMAGE), ("dp3", keys.POINT_CLOUD)],
)
def test_missing_method_specific_key(method, key):
    batch = fake_batch()
    del batch[key]
    _raises(build_tiny(method), batch, key, "missing")


@pytest.mark.parametrize("method", METHODS)
def test_wrong_shapes(method):
    model = build_tiny(method)
    batch = fake_batch()
    one_step = dict(batch, **{keys.STATE: batch[keys.STATE][:, :1]})  # T = 1, not 2
    _raises(model, one_step, keys.STATE, r"shape \(4, 2, 5\)")
    short = dict(batch, **{keys.ACTION: batch[keys.ACTION][:, :8]})
    _raises(model, short, keys.ACTION, "shape")
    flat = dict(batch, **{keys.TACTILE: batch[keys.TACTILE].flatten(2)})
    _raises(model, flat, keys.TACTILE, "shape")


@pytest.mark.parametrize("method", METHODS)
def test_nan_and_inf(method):
    batch = fake_batch()
    batch[keys.STATE][0, 1, 2] = float("nan")
    _raises(build_tiny(method), batch, keys.STATE, "NaN")
    batch = fake_batch()
    batch[keys.ACTION][1, 4, 0] = float("inf")
    _raises(build_tiny(method), batch, keys.ACTION, "NaN or infinite")


def test_pad_mask_must_be_bool():
    batch = fake_batch()
    batch[keys.ACTION_IS_PAD] = batch[keys.ACTION_IS_PAD].float()
    _raises(build_tiny("dp3"), batch, keys.ACTION_IS_PAD, "dtype torch.bool")


def test_point_cloud_size_is_checked():
    batch = fake_batch()
    batch[keys.POINT_CLOUD] = batch[keys.POINT_CLOUD][:, :, :10]
    _raises(build_tiny("dp3"), batch, keys.POINT_CLOUD, "shape")


@pytest.mark.parametrize("build", [build_diffusion_policy, build_dp3])
def test_stats_without_state_or_action_are_refused(build):
    for key in (keys.STATE, keys.ACTION):
        stats = fake_stats()
        del stats[key]
        with pytest.raises(ValueError, match=repr(key)):
            build("dp_small" if build is build_diffusion_policy else "dp3_small", stats)


def test_unknown_config_name():
    with pytest.raises(ValueError, match="dp_huge"):
        build_diffusion_policy("dp_huge", fake_stats())


def test_float_state_dtypes_are_cast():
    batch = fake_batch()
    batch[keys.STATE] = batch[keys.STATE].double()
    assert torch.isfinite(build_tiny("dp3").compute_loss(batch))


def test_dotted_overrides_reach_nested_configs():
    model = build_diffusion_policy(
        "dp_small", fake_stats(), **{"noise.scheduler": "ddim", "unet.down_dims": [32, 64]}
    )
    assert model.config.noise.scheduler == "ddim" and model.config.noise.inference_steps == 100
    assert model.config.unet.down_dims == (32, 64)
    with pytest.raises(ValueError, match=r"'noise\.steps'.*no field 'steps'"):
        build_diffusion_policy("dp_small", fake_stats(), **{"noise.steps": 3})


def test_per_point_cloud_stats_are_enveloped_per_axis():
    stats = fake_stats()
    low = torch.tensor([[-0.5, -0.2, 0.0], [-0.1, -0.6, 0.1]])  # (N = 2, 3), as datasets store
    stats[keys.POINT_CLOUD] = {"min": low.tolist(), "max": (low + 1.0).tolist()}
    model = build_dp3("dp3_small", stats)
    normalizer = model.encoder.point_normalizer
    corners = torch.tensor([[-0.5, -0.6, 0.0], [0.9, 0.8, 1.1]])  # per-axis min / max
    torch.testing.assert_close(normalizer(corners), torch.tensor([[-1.0] * 3, [1.0] * 3]))

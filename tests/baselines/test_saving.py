import json

import pytest
import torch
from baseline_fakes import METHODS, build_tiny, fake_batch

from tacvla.baselines import load_baseline, save_baseline
from tacvla.checkpoint import CONFIG_FILE, MANIFEST_FILE


def _sample(model, batch):
    return model.eval().sample_actions(batch, generator=torch.Generator().manual_seed(3))


@pytest.mark.parametrize("method", METHODS)
def test_round_trip_reproduces_the_outputs(method, tmp_path):
    torch.manual_seed(0)
    model = build_tiny(method)
    batch = fake_batch(batch_size=2)
    save_baseline(model, tmp_path / "ckpt")
    loaded = load_baseline(tmp_path / "ckpt")
    assert type(loaded.config) is type(model.config) and loaded.config == model.config
    torch.testing.assert_close(_sample(loaded, batch), _sample(model, batch), rtol=0, atol=0)
    torch.manual_seed(1)  # a fresh model with other weights gives other actions
    assert not torch.allclose(_sample(build_tiny(method), batch), _sample(model, batch))


def test_unknown_method_is_refused(tmp_path):
    directory = save_baseline(build_tiny("dp3"), tmp_path / "ckpt")
    payload = json.loads((directory / CONFIG_FILE).read_text())
    payload["method"] = "act"
    (directory / CONFIG_FILE).write_text(json.dumps(payload))
    (directory / MANIFEST_FILE).unlink()  # as if written before manifests: no hash refuses it
    with pytest.raises(ValueError, match="'act'"):
        load_baseline(directory)


def test_a_policy_exported_with_the_dropped_training_defaults_still_loads(tmp_path):
    directory = save_baseline(build_tiny("diffusion_policy"), tmp_path / "ckpt")
    payload = json.loads((directory / CONFIG_FILE).read_text())
    payload["config"]["training"] = {"learning_rate": 1e-4, "ema_power": 0.75}
    (directory / CONFIG_FILE).write_text(json.dumps(payload))
    (directory / MANIFEST_FILE).unlink()  # as if written before manifests
    assert load_baseline(directory).config == build_tiny("diffusion_policy").config


def test_a_flow_trained_heads_noise_scale_is_set_at_evaluation(tmp_path):
    from tacvla.baselines.config import NoiseConfig
    from tacvla.evaluate import PolicySource
    from tacvla.methods import get_method

    batch = fake_batch(batch_size=2)
    flow = build_tiny("dp3", noise=NoiseConfig(objective="flow", inference_steps=4))
    folder = get_method("dp3").export(flow, tmp_path / "flow")

    def two_draws(scale):
        model = PolicySource(checkpoint=str(folder), sampling_noise_scale=scale).open()[0].model
        return [model.eval().sample_actions(batch) for _ in range(2)]

    first, second = two_draws(0.0)
    torch.testing.assert_close(first, second, rtol=0, atol=0)  # zero noise: deterministic
    first, second = two_draws(None)
    assert not torch.allclose(first, second)
    diffusion = get_method("dp3").export(build_tiny("dp3"), tmp_path / "diffusion")
    with pytest.raises(ValueError, match="does not sample from flow noise"):
        PolicySource(checkpoint=str(diffusion), sampling_noise_scale=0.0).open()

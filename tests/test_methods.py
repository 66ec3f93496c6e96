import numpy as np
import pytest
import torch

from tacvla import keys
from tacvla.methods import DataSpec, get_method, method_names

PAPER_METHODS = ("tacvla", "no_gating", "no_tactile", "diffusion_policy", "dp3")


def test_registry_holds_the_papers_five_methods_with_their_data_needs():
    assert set(PAPER_METHODS) <= set(method_names())
    modes = {get_method(m).fixed_overrides["tactile_mode"] for m in PAPER_METHODS[:3]}
    assert modes == {"gated", "ungated", "none"}
    assert get_method("tacvla_graded").fixed_overrides == {"tactile_mode": "graded"}
    for name in PAPER_METHODS[3:]:
        method = get_method(name)
        config = method.model_config()
        cameras = () if name == "dp3" else keys.CAMERAS  # DP3 reads the point cloud
        assert method.data_spec(config) == DataSpec(2, 16, name == "dp3", cameras=cameras)
        assert method.execute_steps(config) == 8 and not method.supports_lora
    for name in PAPER_METHODS[:3]:
        method = get_method(name)
        config = method.model_config()
        assert method.data_spec(config) == DataSpec(n_obs_steps=1, action_horizon=10)
        assert method.execute_steps(config) == 5


@pytest.mark.parametrize(
    ("method", "overrides", "spec", "execute_steps"),
    [
        ("tacvla", {"action_horizon": 6}, DataSpec(1, 6), 3),
        ("diffusion_policy", {"horizon": 8, "execute_steps": 4}, DataSpec(2, 8), 4),
        ("dp3", {"n_obs_steps": 3}, DataSpec(3, 16, point_cloud=True, cameras=()), 8),
        (
            "privileged_mlp",
            {"action_horizon": 4},
            DataSpec(1, 4, environment_state=True, cameras=()),
            2,
        ),
        ("tacvla_privileged", {}, DataSpec(1, 10, environment_state=True), 5),
        ("no_tactile_privileged", {}, DataSpec(1, 10, environment_state=True), 5),
    ],
)
def test_the_data_spec_and_executed_steps_follow_the_model_config(
    method, overrides, spec, execute_steps
):
    config = get_method(method).model_config(overrides=overrides)
    assert get_method(method).data_spec(config) == spec
    assert get_method(method).execute_steps(config) == execute_steps


def test_the_privileged_twins_differ_only_in_touch():
    gated = get_method("tacvla_privileged").model_config()
    untouched = get_method("no_tactile_privileged").model_config()
    assert gated.privileged_state and untouched.privileged_state
    assert (gated.tactile_mode, untouched.tactile_mode) == ("gated", "none")
    assert untouched.num_tactile_tokens == 0 < gated.num_tactile_tokens
    assert gated.replace(tactile_mode="none") == untouched


def test_unknown_method_lists_the_known_ones():
    with pytest.raises(KeyError, match="no_gating"):
        get_method("tacvla_v2")


def test_the_ablated_part_cannot_be_overridden():
    with pytest.raises(ValueError, match="fixes"):
        get_method("no_tactile").build_model({}, overrides={"tactile_mode": "gated"})


def _baseline_stats(points: int = 4) -> dict:
    # Dataset stats come per point, (N, 3); each point's range differs from the others'.
    cloud_min = np.array([-0.5, -0.4, 0.0]) + 0.1 * np.arange(points)[:, None]
    return {
        keys.STATE: {"min": [-1.0] * 3, "max": [1.0] * 3},
        keys.ACTION: {"min": [-0.1] * 7, "max": [0.1] * 7},
        keys.TACTILE: {"min": [0.0] * 120, "max": [200.0] * 120},
        keys.POINT_CLOUD: {"min": cloud_min.tolist(), "max": (cloud_min + 1).tolist()},
    }


def test_baseline_overrides_reach_nested_configs_by_dotted_name():
    pytest.importorskip("diffusers")
    from tacvla.baselines import DP_CONFIGS

    method = get_method("diffusion_policy")
    overrides = {"noise.scheduler": "ddim", "noise.inference_steps": 10}
    config = method.build_model(_baseline_stats(), "dp_small", overrides).config
    assert (config.noise.scheduler, config.noise.inference_steps) == ("ddim", 10)
    assert config.noise.train_steps == DP_CONFIGS["dp_small"].noise.train_steps
    with pytest.raises(ValueError, match="no field 'nosie'"):
        method.build_model(_baseline_stats(), "dp_small", {"nosie.scheduler": "ddim"})


def test_dp3_takes_per_point_cloud_stats_from_the_dataset():
    pytest.importorskip("diffusers")
    model = get_method("dp3").build_model(_baseline_stats(), "dp3_small")
    cloud = torch.tensor([[-0.5, -0.4, 0.0], [0.8, 0.9, 1.3]])  # the per-axis envelope
    normalized = model.encoder.point_normalizer(cloud)
    torch.testing.assert_close(normalized, torch.tensor([[-1.0] * 3, [1.0] * 3]))

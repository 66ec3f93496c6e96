import numpy as np
import pytest

from tacvla import keys
from tacvla.methods import _baseline_config, _per_axis, get_method, method_names

PAPER_METHODS = ("tacvla", "no_gating", "no_tactile", "diffusion_policy", "dp3")


def test_registry_holds_the_papers_five_methods_with_their_data_needs():
    assert set(PAPER_METHODS) <= set(method_names())
    modes = {get_method(m).fixed_overrides["tactile_mode"] for m in PAPER_METHODS[:3]}
    assert modes == {"gated", "ungated", "none"}
    for name in PAPER_METHODS[3:]:
        method = get_method(name)
        assert (method.data.n_obs_steps, method.data.action_horizon) == (2, 16)
        assert method.execute_steps == 8 and not method.supports_lora
    assert (
        get_method("dp3").data.point_cloud and not get_method("diffusion_policy").data.point_cloud
    )
    assert all(get_method(m).data.n_obs_steps == 1 for m in PAPER_METHODS[:3])


def test_unknown_method_lists_the_known_ones():
    with pytest.raises(KeyError, match="no_gating"):
        get_method("tacvla_v2")


def test_the_ablated_part_cannot_be_overridden():
    with pytest.raises(ValueError, match="fixes"):
        get_method("no_tactile").build_model({}, overrides={"tactile_mode": "gated"})


def test_baseline_overrides_reach_nested_configs_by_dotted_name():
    pytest.importorskip("diffusers")
    from tacvla.baselines import DP_CONFIGS

    config = _baseline_config(
        DP_CONFIGS, "dp_small", {"noise.scheduler": "ddim", "noise.inference_steps": 10}
    )
    assert (config.noise.scheduler, config.noise.inference_steps) == ("ddim", 10)
    assert config.noise.train_steps == DP_CONFIGS["dp_small"].noise.train_steps
    with pytest.raises(ValueError, match="no field 'nosie'"):
        _baseline_config(DP_CONFIGS, "dp_small", {"nosie.scheduler": "ddim"})


def test_point_cloud_stats_reduce_from_per_point_to_per_axis():
    cloud = np.array([[[0.0, 1.0, 2.0], [4.0, -1.0, 0.0]]])  # (1, N=2, 3)
    stats = {
        keys.POINT_CLOUD: {"min": cloud[0], "max": cloud[0] + 1, "mean": cloud[0], "count": [5]},
        keys.STATE: {"min": np.zeros(2)},
    }
    reduced = _per_axis(stats)[keys.POINT_CLOUD]
    np.testing.assert_array_equal(reduced["min"], [0.0, -1.0, 0.0])
    np.testing.assert_array_equal(reduced["max"], [5.0, 2.0, 3.0])
    np.testing.assert_array_equal(reduced["mean"], [2.0, 0.0, 1.0])
    assert _per_axis(stats)[keys.STATE] is stats[keys.STATE]

import pytest
import torch

from tacvla import keys
from tacvla.baselines import build_diffusion_policy, build_dp3
from tacvla.baselines.unet1d import ConditionalUnet1D


def _unet() -> ConditionalUnet1D:
    torch.manual_seed(0)
    return ConditionalUnet1D(action_dim=3, global_cond_dim=10, down_dims=(16, 32, 64))


def test_output_has_the_input_shape():
    out = _unet()(torch.randn(2, 16, 3), torch.tensor([0, 99]), torch.randn(2, 10))
    assert out.shape == (2, 16, 3)


def test_film_condition_changes_the_output():
    unet = _unet()
    x, steps = torch.randn(1, 16, 3).expand(2, -1, -1), torch.tensor([5, 5])
    cond = torch.randn(2, 10)
    out = unet(x, steps, cond)
    assert not torch.allclose(out[0], out[1], atol=1e-4)
    same = unet(x, steps, cond[:1].expand(2, -1))
    torch.testing.assert_close(same[0], same[1])


def test_diffusion_step_changes_the_output():
    unet = _unet()
    x, cond = torch.randn(1, 16, 3).expand(2, -1, -1), torch.randn(1, 10).expand(2, -1)
    out = unet(x, torch.tensor([1, 90]), cond)
    assert not torch.allclose(out[0], out[1], atol=1e-4)


def test_indivisible_horizon_is_refused():
    with pytest.raises(ValueError, match="divisible by 4"):
        _unet()(torch.randn(1, 10, 3), torch.tensor([0]), torch.randn(1, 10))


@pytest.mark.parametrize(
    ("build", "name"), [(build_diffusion_policy, "dp_default"), (build_dp3, "dp3_default")]
)
def test_public_default_sizes(build, name):
    """The public ConditionalUnet1D with down dims [512, 1024, 2048] has about 2.5e8
    parameters (the number diffusion_policy prints at start-up); ours must be in range."""
    stats = {
        keys.STATE: {"min": [-1.0] * 8, "max": [1.0] * 8},
        keys.ACTION: {"min": [-1.0] * 7, "max": [1.0] * 7},
    }
    with torch.device("meta"):  # count without allocating a gigabyte
        model = build(name, stats)
    unet = sum(p.numel() for p in model.head.unet.parameters())
    assert 2.4e8 < unet < 2.7e8
    assert model.head.unet.downsamplings == 2


def test_bench_prints_a_row_per_config(capsys):
    from tacvla.baselines import bench

    bench.main(["--configs", "dp3_small", "--batch-size", "2", "--steps", "1", "--state-dim", "3"])
    rows = capsys.readouterr().out.strip().splitlines()
    assert len(rows) == 3 and rows[-1].startswith("| dp3_small | ")

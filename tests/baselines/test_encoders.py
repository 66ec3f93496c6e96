import torch

from tacvla.baselines.encoders import PointCloudEncoder, TactileEncoder, mlp
from tacvla.baselines.vision import ImageEncoder, ResNet18, SpatialSoftmax


def test_resnet18_matches_the_standard_trunk():
    # torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in the classifier;
    # GroupNorm has the same affine parameters as the BatchNorm it replaces.
    trunk = ResNet18(width=64)
    assert sum(p.numel() for p in trunk.parameters()) == 11_689_512 - 513_000
    assert trunk(torch.zeros(1, 3, 64, 96)).shape == (1, 512, 2, 3)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in trunk.modules())


def test_spatial_softmax_finds_a_hot_spot():
    pool = SpatialSoftmax(in_channels=1, num_keypoints=1)
    with torch.no_grad():
        pool.keypoints.weight.fill_(1.0)
        pool.keypoints.bias.zero_()
    features = torch.zeros(1, 1, 5, 9)
    features[0, 0, 4, 0] = 50.0  # bottom-left corner
    x, y = pool(features)[0]
    torch.testing.assert_close(x, torch.tensor(-1.0), atol=1e-3, rtol=0)
    torch.testing.assert_close(y, torch.tensor(1.0), atol=1e-3, rtol=0)


def test_crops_are_centred_in_eval_and_random_in_training():
    torch.manual_seed(0)
    encoder = ImageEncoder(image_size=20, crop_size=16, width=8, num_keypoints=4, feature_dim=8)
    images = torch.arange(2 * 3 * 20 * 20, dtype=torch.float32).reshape(2, 3, 20, 20)
    centred = encoder.eval()._crop(images)
    torch.testing.assert_close(centred, images[..., 2:18, 2:18])
    encoder.train()
    crops = [encoder._crop(images) for _ in range(8)]
    assert all(c.shape == (2, 3, 16, 16) for c in crops)
    assert any(not torch.equal(c, centred) for c in crops)
    # each crop is a contiguous window of its own image
    top, left = divmod(int(crops[0][0, 0, 0, 0].item()) % 400, 20)
    torch.testing.assert_close(crops[0][0], images[0, :, top : top + 16, left : left + 16])


def test_point_encoder_ignores_point_order():
    torch.manual_seed(0)
    encoder = PointCloudEncoder(feature_dim=64)
    points = torch.randn(2, 100, 3)
    shuffled = points[:, torch.randperm(100)]
    torch.testing.assert_close(encoder(shuffled), encoder(points))
    assert encoder(points).shape == (2, 64)


def test_tactile_encoder_sees_where_the_pad_is_pressed():
    torch.manual_seed(0)
    encoder = TactileEncoder(channels=8, feature_dim=32)
    top, bottom = torch.zeros(1, 15, 8), torch.zeros(1, 15, 8)
    top[0, 1, 3], bottom[0, 13, 3] = 1.0, 1.0
    assert encoder(top).shape == (1, 32)
    assert not torch.allclose(encoder(top), encoder(bottom))


def test_state_mlp_has_no_activation_after_the_last_layer():
    layers = mlp(5, (64, 64))
    assert [type(m).__name__ for m in layers] == ["Linear", "ReLU", "Linear"]

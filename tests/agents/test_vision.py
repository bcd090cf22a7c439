"""ResNet-18 (GroupNorm) backbone, image crops and the dict-observation encoder."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from agents.nets.resnet import ResNet18
from agents.nets.vision import ImageCrop, MultiImageObsEncoder

TO = 2
SHAPE_META = {
    "obs": {
        "wrist": {"shape": (3, 32, 32), "type": "rgb"},
        "front": {"shape": (3, 32, 32), "type": "rgb"},
        "agent_pos": {"shape": (2,), "type": "low_dim"},
        "joints": {"shape": (3,)},
    },
    "action": {"shape": (2,)},
}


def make_obs(batch: int = 2, size: int = 32) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "wrist": torch.rand(batch, TO, 3, size, size, generator=g) * 2 - 1,
        "front": torch.rand(batch, TO, 3, size, size, generator=g) * 2 - 1,
        "agent_pos": torch.randn(batch, TO, 2, generator=g),
        "joints": torch.randn(batch, TO, 3, generator=g),
    }


def encoder(**kwargs) -> MultiImageObsEncoder:
    torch.manual_seed(0)
    return MultiImageObsEncoder(SHAPE_META, n_obs_steps=TO, **{"crop_shape": (28, 28), **kwargs})


def test_resnet18_features_and_size() -> None:
    net = ResNet18()
    # torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in the dropped fc.
    assert sum(p.numel() for p in net.parameters()) == 11_689_512 - 513_000
    with torch.no_grad():
        assert net(torch.randn(2, 3, 84, 84)).shape == (2, ResNet18.output_dim)
        assert net(torch.randn(1, 3, 32, 32)).shape == (1, 512)


def test_groupnorm_everywhere_no_batchnorm() -> None:
    modules = list(encoder().modules())
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in modules)
    norms = [m for m in modules if isinstance(m, nn.GroupNorm)]
    assert len(norms) == 2 * 20  # per ResNet-18: stem, 16 in blocks, 3 in downsamples
    assert all(m.num_groups == m.num_channels // 16 for m in norms)


def test_matches_torchvision_resnet18_with_groupnorm() -> None:
    torchvision = pytest.importorskip("torchvision")
    reference = torchvision.models.resnet18(weights=None)
    reference.fc = nn.Identity()

    def to_groupnorm(module: nn.Module) -> None:
        for name, child in module.named_children():
            if isinstance(child, nn.BatchNorm2d):
                setattr(module, name, nn.GroupNorm(child.num_features // 16, child.num_features))
            else:
                to_groupnorm(child)

    to_groupnorm(reference)
    ours = ResNet18()
    shapes = {n: p.shape for n, p in ours.named_parameters()}
    assert shapes == {n: p.shape for n, p in reference.named_parameters()}
    ours.load_state_dict(reference.state_dict())  # same names: checkpoints interchange
    x = torch.randn(2, 3, 84, 84)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), reference(x))


def test_crop_is_centred_in_eval_and_random_in_training() -> None:
    # Pixel value = its flat position, so a crop's first pixel tells where it was taken.
    images = torch.arange(16 * 20, dtype=torch.float32).reshape(1, 1, 16, 20).repeat(64, 3, 1, 1)
    crop = ImageCrop((12, 14)).eval()
    torch.testing.assert_close(crop(images), images[:, :, 2:14, 3:17])
    crop.train()
    torch.manual_seed(0)
    out = crop(images)
    assert out.shape == (64, 3, 12, 14)
    tops, lefts = (out[:, 0, 0, 0] // 20).long(), (out[:, 0, 0, 0] % 20).long()
    assert tops.max() <= 4 and lefts.max() <= 6
    assert len(set(zip(tops.tolist(), lefts.tolist(), strict=True))) > 10  # offsets per image
    for i in range(64):
        window = images[i, :, tops[i] : tops[i] + 12, lefts[i] : lefts[i] + 14]
        torch.testing.assert_close(out[i], window)
    torch.manual_seed(0)
    torch.testing.assert_close(crop(images), out)


def test_crop_by_slices_and_by_gather_take_the_same_pixels() -> None:
    """The CPU's per-image slices and the gather used on other devices crop alike, from the
    same draws of torch's generator, and pass gradients back to the image alike."""
    images = torch.randn(32, 3, 16, 20, requires_grad=True)
    crops = {}
    for cpu_slices in (True, False):
        crop = ImageCrop((12, 14), cpu_slices=cpu_slices).train()
        torch.manual_seed(1)
        out = crop(images)
        (grad,) = torch.autograd.grad((out * torch.arange(out.numel()).view_as(out)).sum(),
                                      images)  # fmt: skip
        crops[cpu_slices] = out.detach(), grad
    assert torch.equal(crops[True][0], crops[False][0])
    assert torch.equal(crops[True][1], crops[False][1])


def test_encoder_output_dim_and_layout() -> None:
    enc = encoder().eval()
    assert enc.rgb_keys == ("front", "wrist") and enc.low_dim_keys == ("agent_pos", "joints")
    assert enc.output_dim == TO * (2 * 512 + 2 + 3)
    obs = make_obs()
    with torch.no_grad():
        out = enc(obs)
    assert out.shape == (2, enc.output_dim)
    # Time-major: each frame is [front, wrist, agent_pos, joints]; low-dim values pass raw.
    frames = out.reshape(2, TO, -1)
    torch.testing.assert_close(frames[..., 1024:1026], obs["agent_pos"])
    torch.testing.assert_close(frames[..., 1026:], obs["joints"])


def test_encoder_train_crops_randomly_eval_is_deterministic() -> None:
    enc = encoder()
    obs = make_obs()
    with torch.no_grad():
        enc.eval()
        torch.testing.assert_close(enc(obs), enc(obs), rtol=0, atol=0)
        enc.train()
        assert not torch.allclose(enc(obs), enc(obs))
    full = encoder(crop_shape=None).eval()
    assert isinstance(full.crop, nn.Identity)
    with torch.no_grad():
        assert full(obs).shape == (2, full.output_dim)


def test_gradients_reach_every_encoder_parameter() -> None:
    enc = encoder()
    enc(make_obs()).square().mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.parameters())


def test_bad_observations_are_rejected() -> None:
    enc = encoder()
    obs = make_obs()
    with pytest.raises(ValueError, match=r"obs keys must be \['agent_pos', 'front'"):
        enc({k: v for k, v in obs.items() if k != "front"})
    with pytest.raises(
        ValueError, match=r"'wrist': expected .* \(2, 2, 3, 32, 32\), got \(2, 2, 3, 24"
    ):
        enc({**obs, "wrist": obs["wrist"][..., :24, :24]})
    with pytest.raises(ValueError, match=r"'joints': expected .* \(2, 2, 3\), got \(2, 3, 3\)"):
        enc({**obs, "joints": torch.zeros(2, 3, 3)})
    with pytest.raises(ValueError, match="must be float in"):
        enc({**obs, "front": obs["front"].to(torch.uint8)})


def test_bad_shape_meta_is_rejected() -> None:
    with pytest.raises(ValueError, match=r"crop_shape \(40, 40\) does not fit"):
        encoder(crop_shape=(40, 40))
    with pytest.raises(ValueError, match="needs an 'obs' entry"):
        MultiImageObsEncoder(SHAPE_META["obs"], n_obs_steps=TO)
    with pytest.raises(ValueError, match=r"needs a \(C, H, W\) shape"):
        MultiImageObsEncoder({"obs": {"cam": {"shape": (32, 32), "type": "rgb"}}}, TO)
    with pytest.raises(ValueError, match="type must be one of"):
        MultiImageObsEncoder({"obs": {"depth": {"shape": (1, 8, 8), "type": "depth"}}}, TO)

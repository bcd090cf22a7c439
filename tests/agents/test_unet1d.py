"""ConditionalUnet1D: shapes per preset, input validation, conditioning, gradients."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from agents.nets.unet1d import UNET_PRESETS, ConditionalUnet1D

ACTION_DIM, COND_DIM = 3, 10


def tiny(**overrides) -> ConditionalUnet1D:
    torch.manual_seed(0)
    return ConditionalUnet1D.from_preset("tiny", ACTION_DIM, COND_DIM, **overrides)


def inputs(batch: int = 4, horizon: int = 16) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return (
        torch.randn(batch, horizon, ACTION_DIM, generator=g),
        torch.rand(batch, generator=g) * 100,
        torch.randn(batch, COND_DIM, generator=g),
    )


@pytest.mark.parametrize("preset", list(UNET_PRESETS))
def test_output_shape_per_preset(preset: str) -> None:
    # One build per preset: the image preset alone has ~250M parameters.
    net = ConditionalUnet1D.from_preset(preset, ACTION_DIM, COND_DIM)
    for horizon in (8, 16):
        with torch.no_grad():
            out = net(*inputs(batch=2, horizon=horizon))
        assert out.shape == (2, horizon, ACTION_DIM)
        assert torch.isfinite(out).all()


def test_dp_preset_matches_diffusion_policy_size() -> None:
    # DP's push-T low-dim U-Net (action 2, 2 frames of a 20-D obs) reports 6.5e7 parameters.
    net = ConditionalUnet1D.from_preset("dp", action_dim=2, global_cond_dim=40)
    assert sum(p.numel() for p in net.parameters()) == pytest.approx(6.5e7, rel=0.02)


def test_preset_overrides_and_unknown_preset() -> None:
    net = tiny(down_dims=(16, 32), kernel_size=5)
    assert net.down_dims == (16, 32) and net.horizon_divisor == 2
    with pytest.raises(ValueError, match=r"unknown U-Net preset 'huge'.*'tiny'"):
        ConditionalUnet1D.from_preset("huge", ACTION_DIM, COND_DIM)


def test_horizon_not_divisible_is_rejected_at_construction_and_forward() -> None:
    with pytest.raises(ValueError, match="horizon 10 is not divisible by 4"):
        tiny(horizon=10)
    net = tiny()
    sample, t, cond = inputs(horizon=16)
    with pytest.raises(ValueError, match="horizon 6 is not divisible by 4"):
        net(sample[:, :6], t, cond)
    # Two levels halve once, so 6 is fine there.
    assert tiny(down_dims=(16, 32), horizon=6)(sample[:, :6], t, cond).shape == (4, 6, 3)


def test_wrong_shapes_are_rejected() -> None:
    net = tiny()
    sample, t, cond = inputs()
    with pytest.raises(ValueError, match=r"sample must be \(B, H, 3\), got \(4, 16, 2\)"):
        net(sample[..., :2], t, cond)
    with pytest.raises(ValueError, match=r"global_cond must be \(4, 10\), got \(4, 9\)"):
        net(sample, t, cond[:, :9])
    with pytest.raises(ValueError, match=r"timestep must be \(4,\)"):
        net(sample, t[:3], cond)
    with pytest.raises(ValueError, match="n_groups=8 must divide"):
        tiny(down_dims=(12, 24, 48))
    with pytest.raises(ValueError, match="kernel_size must be odd"):
        tiny(kernel_size=4)


def test_scalar_timestep_broadcasts() -> None:
    net = tiny()
    sample, _, cond = inputs()
    expected = net(sample, torch.full((4,), 7), cond)
    torch.testing.assert_close(net(sample, torch.tensor(7), cond), expected)


def test_global_cond_and_time_change_the_output() -> None:
    net = tiny()
    sample, t, cond = inputs()
    base = net(sample, t, cond)
    assert not torch.allclose(net(sample, t, cond + 1), base, atol=1e-4)
    assert not torch.allclose(net(sample, t + 10, cond), base, atol=1e-4)
    # The conditioning is per sample: changing sample 0's condition leaves the others alone.
    cond0 = cond.clone()
    cond0[0] += 1
    out = net(sample, t, cond0)
    assert not torch.allclose(out[0], base[0], atol=1e-4)
    torch.testing.assert_close(out[1:], base[1:])


def test_bias_only_film_variant() -> None:
    net = tiny(cond_predict_scale=False)
    sample, t, cond = inputs()
    assert not torch.allclose(net(sample, t, cond + 1), net(sample, t, cond), atol=1e-4)


def test_gradients_reach_every_parameter() -> None:
    net = tiny()
    # The final 1x1 conv of DP's net is not zero-initialised, so every weight gets a signal.
    net(*inputs()).square().mean().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum()]
    assert not missing


def test_uses_groupnorm_and_mish_only() -> None:
    net = tiny()
    kinds = {type(m) for m in net.modules()}
    assert nn.GroupNorm in kinds and nn.Mish in kinds
    assert not any(issubclass(k, nn.modules.batchnorm._BatchNorm) for k in kinds)

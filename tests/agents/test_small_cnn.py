"""The CPU image backbone: spatial softmax, SmallConvNet, and CnnUnetPolicy built with it."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from agent_test_utils import IMAGE_SIZE, make_agent, random_episodes
from torch import nn

from agents import CotAgent, load
from agents.config import IMAGE_BACKBONES
from agents.nets.conv import SmallConvNet, SpatialSoftmax
from agents.nets.vision import _BACKBONES, MultiImageObsEncoder
from cot_gym.tasks import PUSHT_PIXEL_CPU_RECIPE

#: The CPU recipe's policy at a test's size: tiny U-Net, a 2-width small-cnn on a 12x12 crop.
TINY_SMALL_CNN_KWARGS = {
    **PUSHT_PIXEL_CPU_RECIPE["policy_kwargs"],
    "preset": "tiny",
    "obs_encoder_kwargs": {"backbone": "small-cnn", "crop_shape": (12, 12),
                           "backbone_kwargs": {"widths": (16, 32), "patch": 2}},
}  # fmt: skip

SHAPE_META = {"obs": {"pixels": {"shape": (3, 96, 96), "type": "rgb"},
                      "agent_pos": {"shape": (2,)}}}  # fmt: skip


def test_backbone_names_are_the_configs() -> None:
    assert tuple(_BACKBONES) == IMAGE_BACKBONES


def test_spatial_softmax_returns_the_peak_coordinates() -> None:
    head = SpatialSoftmax(in_channels=1, num_keypoints=1)
    with torch.no_grad():
        head.keypoints.weight.fill_(100.0)  # a sharp softmax: all mass on the peak
        head.keypoints.bias.zero_()
    features = torch.zeros(2, 1, 5, 7)
    features[0, 0, 1, 3] = 1.0  # row 1 of 5 -> y = -0.5; column 3 of 7 -> x = 0
    features[1, 0, 4, 0] = 1.0  # bottom-left corner -> (x, y) = (-1, 1)
    out = head(features)
    torch.testing.assert_close(out, torch.tensor([[0.0, -0.5], [-1.0, 1.0]]), atol=1e-4, rtol=0)


def test_small_cnn_shapes_and_groupnorm() -> None:
    net = SmallConvNet(3, widths=(32, 64, 128), patch=4, num_keypoints=16)
    assert net.output_dim == 32
    with torch.no_grad():
        assert net(torch.randn(3, 3, 84, 84)).shape == (3, 32)
        assert net.features(torch.randn(1, 3, 84, 84)).shape == (1, 128, 6, 6)
    modules = list(net.modules())
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in modules)
    norms = [m for m in modules if isinstance(m, nn.GroupNorm)]
    assert [m.num_channels // m.num_groups for m in norms] == [16, 16, 16]


def test_small_cnn_features_do_not_depend_on_the_batch() -> None:
    net = SmallConvNet().eval()
    images = torch.randn(4, 3, 84, 84)
    with torch.no_grad():
        torch.testing.assert_close(net(images)[:1], net(images[:1]))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"widths": (24, 64)}, "multiples of 16"), ({"widths": ()}, "at least one"),
     ({"patch": 0}, "patch must be >= 1"), ({"num_keypoints": 0}, "num_keypoints >= 1")],
)  # fmt: skip
def test_small_cnn_rejects_bad_settings(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        SmallConvNet(**kwargs)


def test_encoder_with_small_cnn_output_dim_and_errors() -> None:
    encoder = MultiImageObsEncoder(
        SHAPE_META, n_obs_steps=2, backbone="small-cnn", backbone_kwargs={"num_keypoints": 8}
    )
    assert encoder.output_dim == 2 * (16 + 2)
    obs = {"pixels": torch.rand(5, 2, 3, 96, 96) * 2 - 1, "agent_pos": torch.zeros(5, 2, 2)}
    assert encoder(obs).shape == (5, encoder.output_dim)
    with pytest.raises(ValueError, match=r"unknown image backbone 'vgg'.*'small-cnn'"):
        MultiImageObsEncoder(SHAPE_META, n_obs_steps=2, backbone="vgg")
    with pytest.raises(ValueError, match="resnet18 backbone takes no settings"):
        MultiImageObsEncoder(SHAPE_META, 2, backbone_kwargs={"widths": (16,)})
    with pytest.raises(ValueError, match=r"\['width'\] are not settings of 'small-cnn'"):
        MultiImageObsEncoder(SHAPE_META, 2, backbone="small-cnn", backbone_kwargs={"width": 8})


def test_agent_with_small_cnn_trains_saves_and_loads(tmp_path) -> None:
    policy_kwargs = TINY_SMALL_CNN_KWARGS
    agent = make_agent(CotAgent, "CnnUnetPolicy", batch_size=8, policy_kwargs=policy_kwargs)
    agent.learn(random_episodes(images=True), 3, progress_bar=False)
    assert isinstance(agent.policy.obs_encoder.backbones["image"], SmallConvNet)
    rng = np.random.default_rng(1)
    obs = {
        "image": rng.integers(0, 256, (3, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8),
        "state": rng.normal(size=(3, 3)).astype(np.float32),
    }
    before, _ = agent.predict(obs, deterministic=True)
    loaded = load(agent.save(tmp_path / "agent"), device="cpu")
    assert loaded.config.policy_kwargs["obs_encoder_kwargs"]["backbone"] == "small-cnn"
    after, _ = loaded.predict(obs, deterministic=True)
    assert before.shape == (3, 2) and np.isfinite(before).all()
    np.testing.assert_array_equal(before, after)


def test_the_default_cpu_path_is_onnxruntime_and_leaves_the_network_in_eval_mode() -> None:
    # A random crop in training mode makes every eager call differ: building the ONNX graph
    # must not leave the network training (the exporter restores its wrapper's mode).
    policy_kwargs = TINY_SMALL_CNN_KWARGS
    agent = make_agent(CotAgent, "CnnUnetPolicy", batch_size=8, policy_kwargs=policy_kwargs)
    agent.learn(random_episodes(images=True), 2, progress_bar=False)
    rng = np.random.default_rng(2)
    obs = {
        "image": rng.integers(0, 256, (2, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8),
        "state": rng.normal(size=(2, 3)).astype(np.float32),
    }
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no fall back to TorchScript
        fast, _ = agent.predict(obs, deterministic=True)
    assert [key[2] for key in agent._traced_samplers] == ["onnxruntime"]
    network = agent.ema.averaged if agent.ema is not None else agent.policy
    assert not any(m.training for m in network.modules())
    agent.fast_predict = False
    np.testing.assert_allclose(fast, agent.predict(obs, deterministic=True)[0], atol=1e-4)

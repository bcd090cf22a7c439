"""DiffusionAgent: DDPM epsilon-prediction training and DDIM sampling with exact NFE."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from agent_test_utils import make_agent, random_episodes

from agents import DiffusionAgent
from agents.data import Demonstrations, WindowDataset
from agents.diffusion_agent import DiffusionBatchBuilder


def windows(horizon: int = 4) -> WindowDataset:
    return WindowDataset(Demonstrations.from_dataset(random_episodes()), horizon, 2, 2)


def test_batch_builder_draws_noise_and_steps_from_the_batch_rng() -> None:
    data = windows()
    build = DiffusionBatchBuilder(data, num_train_timesteps=100, batch_size=512)
    batch = build(np.random.default_rng(0))
    assert batch["noise"].shape == batch["actions"].shape == (512, 4, 2)
    assert batch["noise"].dtype == np.float32
    assert batch["timesteps"].dtype == np.int64
    assert batch["timesteps"].min() >= 0 and batch["timesteps"].max() <= 99
    assert len(np.unique(batch["timesteps"])) > 90  # uniform over all 100 steps
    assert abs(batch["noise"].mean()) < 0.05 and abs(batch["noise"].std() - 1) < 0.05
    again = build(np.random.default_rng(0))
    for key in ("noise", "timesteps", "actions"):
        np.testing.assert_array_equal(again[key], batch[key])


def test_loss_is_epsilon_regression_on_the_forward_process() -> None:
    agent = make_agent(DiffusionAgent).learn(random_episodes(), 1, progress_bar=False)
    data = windows()
    batch = agent._to_device(
        torch.utils.data.default_convert(
            DiffusionBatchBuilder(data, 100, 8)(np.random.default_rng(1))
        )
    )
    model = agent.policy
    a = agent.noise_scheduler.alphas_cumprod.float()[batch["timesteps"]][:, None, None]
    x_t = a.sqrt() * batch["actions"] + (1 - a).sqrt() * batch["noise"]
    with torch.no_grad():
        expected = F.mse_loss(
            model(x_t, batch["timesteps"], model.encode(batch["obs"])), batch["noise"]
        )
        torch.testing.assert_close(agent._loss(model, batch), expected)


def test_ddim_spends_exactly_nfe_steps_at_dp_step_indices(monkeypatch: pytest.MonkeyPatch) -> None:
    agent = make_agent(DiffusionAgent, "UnetPolicy").learn(random_episodes(), 1, progress_bar=False)
    seen: list[list[int]] = []
    net_forward = agent.inference_model.forward

    def spy(sample, timestep, global_cond):
        seen.append(timestep.tolist())
        return net_forward(sample, timestep, global_cond)

    monkeypatch.setattr(agent.inference_model, "forward", spy)
    # A TorchScript trace calls the network once per step; ONNX export then checks the graph
    # against an eager run, which would count every step twice.
    agent.predict_backend = "torchscript"
    obs = np.zeros((2, 3), np.float32)
    # DDIM 100 on the eager path: tracing its 100 unrolled calls would take a minute here.
    for nfe, fast in ((1, True), (2, True), (4, True), (20, True), (100, False)):
        seen.clear()
        agent.nfe = nfe  # a plain attribute, read at every predict
        agent.fast_predict = fast
        agent.predict(obs, deterministic=True)
        assert agent.last_nfe == nfe == len(seen)
        stride = 100 // nfe
        # DP's leading DDIM spacing; the network sees the raw step index as time.
        assert [t[0] for t in seen] == list(range((nfe - 1) * stride, -1, -stride))
        assert all(len(set(t)) == 1 and len(t) == 2 for t in seen)


@pytest.mark.parametrize("nfe", [0, 101, 2.5, True, None])
def test_nfe_out_of_range_is_refused(nfe) -> None:
    with pytest.raises(
        ValueError, match=r"nfe must be an integer in \[1, num_train_timesteps=100\]"
    ):
        make_agent(DiffusionAgent, nfe=nfe)


def test_nfe_changed_after_training_is_checked_at_predict() -> None:
    agent = make_agent(DiffusionAgent, num_train_timesteps=10, nfe=10)
    agent.learn(random_episodes(), 1, progress_bar=False)
    agent.nfe = 11
    with pytest.raises(ValueError, match=r"num_train_timesteps=10\].*got 11"):
        agent.predict(np.zeros(3, np.float32))

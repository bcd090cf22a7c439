"""`TrainConfig.precision`: a bfloat16 training step trains (finite, float32 weights that
move differently from a float32 run's), predicts in float32, and is kept by save / load."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from agent_test_utils import make_agent, random_episodes

from agents import CotAgent, DiffusionAgent


@pytest.mark.parametrize("agent_cls", [CotAgent, DiffusionAgent])
def test_a_bfloat16_step_trains_float32_weights_and_predicts_float32(agent_cls, tmp_path):
    data = random_episodes()
    full = make_agent(agent_cls).learn(data, 5, progress_bar=False)
    half = make_agent(agent_cls, precision="bfloat16").learn(data, 5, progress_bar=False)
    weights = dict(half.policy.named_parameters())
    assert all(w.dtype == torch.float32 and torch.isfinite(w).all() for w in weights.values())
    moved = [not torch.equal(w, weights[n]) for n, w in full.policy.named_parameters()]
    assert any(moved)  # the autocast step computed something else than the float32 one
    action, _ = half.predict(np.zeros((2, 3), np.float32), deterministic=True)
    assert action.dtype == np.float32 and np.isfinite(action).all()
    loaded = agent_cls.load(half.save(tmp_path / "half.zip"))
    assert loaded.config.precision == "bfloat16"


def test_an_unknown_precision_is_refused():
    with pytest.raises(ValueError, match="precision must be one of"):
        make_agent(CotAgent, precision="float16")

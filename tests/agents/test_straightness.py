"""`agents.flow.straightness`: the one-step chunk's distance from the dopri5 chunk."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from agent_test_utils import make_agent, random_episodes

from agents import CotAgent
from agents.flow.straightness import chunk_straightness, deviation


class FieldOnly(torch.nn.Module):
    """A stand-in network: ``v(x, t) = field(x)``, whatever the observation."""

    def __init__(self, field) -> None:
        super().__init__()
        self.field = field

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.zeros(next(iter(obs.values())).shape[0], 1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.field(x)


def trained_agent() -> CotAgent:
    return make_agent(CotAgent).learn(random_episodes(), n_steps=3, progress_bar=False)


def windows(n: int) -> np.ndarray:
    return np.random.default_rng(1).normal(size=(n, 2, 3)).astype(np.float32)


def test_a_straight_field_gives_zero_and_a_curved_one_its_exact_gap():
    x0 = torch.randn(32, 4, 2, generator=torch.Generator().manual_seed(0))
    straight, _ = deviation(lambda x, t: torch.ones_like(x), x0)
    assert straight.abs().max() < 1e-4
    # v = -x: one Euler step lands on 0, the exact flow on x0 / e.
    curved, spent = deviation(lambda x, t: -x, x0)
    torch.testing.assert_close(curved, -x0 / math.e, rtol=1e-3, atol=1e-4)
    assert spent > 2  # the reference adapted its steps


def test_agent_straightness_is_the_rms_gap_in_normalised_units():
    agent = trained_agent()
    agent.ema, agent.policy = None, FieldOnly(lambda x: -x)
    result = chunk_straightness(agent, windows(40), seed=2, batch_size=16)
    assert result.windows == 40 and result.per_dimension.shape == (2,)
    # |x_euler - x_ref| = |x0| / e, from the seeded noise (40 windows, horizon 4, 2-D).
    x0 = torch.randn(40, 4, 2, generator=torch.Generator().manual_seed(2)).double()
    rms = float(x0.pow(2).mean((1, 2)).sqrt().mean())
    assert result.distance == pytest.approx(rms / math.e, rel=1e-3)
    per_dim = x0.pow(2).mean(1).sqrt().mean(0) / math.e
    np.testing.assert_allclose(result.per_dimension, per_dim.numpy(), rtol=1e-3)
    agent.policy = FieldOnly(lambda x: torch.full_like(x, 0.5))
    assert chunk_straightness(agent, windows(40)).distance < 1e-4


def test_same_seed_same_number_and_a_trained_agent_runs_end_to_end():
    agent = trained_agent()
    first = chunk_straightness(agent, windows(10), seed=3)
    assert first.distance == chunk_straightness(agent, windows(10), seed=3).distance
    assert first.distance > 0 and first.reference_nfe > 1
    # Midpoint NFE 2 is another few-step sampler on the same footing.
    assert chunk_straightness(agent, windows(10), "midpoint", 2, seed=3).windows == 10


def test_bad_input_is_refused():
    agent = trained_agent()
    with pytest.raises(ValueError, match="expected at least one"):
        chunk_straightness(agent, np.zeros((0, 2, 3), np.float32))
    with pytest.raises(RuntimeError, match="no network"):
        chunk_straightness(make_agent(CotAgent), windows(2))

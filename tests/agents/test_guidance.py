"""Inpainting guidance (Real-Time Chunking) inside the flow and DDIM samplers."""

import numpy as np
import pytest
import torch
from agent_test_utils import trained_point_agent

from agents.guidance import guidance_weight, step_capped

WEIGHTS = np.array([1.0, 1.0, 0.5, 0.0], dtype=np.float32)


def test_guidance_weight_is_capped_near_noise_and_vanishes_at_the_data():
    t = torch.tensor([0.0, 0.5, 0.9, 1.0])
    w = guidance_weight(t, max_guidance=5.0)
    # (1 - t) / (t r^2) with r^2 = (1 - t)^2 / (t^2 + (1 - t)^2): inf, 2, 9.1, then 0 at t = 1
    expected_09 = 0.1 / (0.9 * (0.01 / (0.81 + 0.01)))
    np.testing.assert_allclose(w.numpy(), [5.0, 2.0, min(5.0, expected_09), 0.0], rtol=1e-5)
    assert step_capped(5.0, 1) == 2.0 and step_capped(5.0, 10) == 5.0


@pytest.mark.parametrize("name", ["CotAgent", "DiffusionAgent"])
def test_zero_weights_sample_exactly_the_unguided_chunk(name):
    agent = trained_point_agent(name)
    window = np.array([[0.3, -0.4], [0.2, -0.3]], dtype=np.float32)
    plain = agent.predict_chunks(window, deterministic=True)
    target = np.full((agent.horizon, 2), 0.9, dtype=np.float32)
    free = agent.predict_inpainted(window, target, np.zeros(agent.horizon), deterministic=True)
    np.testing.assert_allclose(free, plain, atol=1e-5)


@pytest.mark.parametrize(("name", "solver", "nfe"), [
    ("CotAgent", "midpoint", 2), ("CotAgent", "midpoint", 4), ("DiffusionAgent", None, 8),
])  # fmt: skip
def test_guidance_pulls_the_weighted_rows_towards_the_target(name, solver, nfe):
    agent = trained_point_agent(name)
    if solver is not None:
        agent.solver = solver
    agent.nfe = nfe
    rng = np.random.default_rng(0)
    windows = rng.uniform(-1, 1, (16, 2, 2)).astype(np.float32)
    # Targets the policy would draw for other observations: reachable, but not from here.
    targets = agent.predict_chunks(rng.uniform(-1, 1, (16, 2, 2)).astype(np.float32))
    plain = agent.predict_chunks(windows, deterministic=True)
    guided = agent.predict_inpainted(windows, targets, WEIGHTS, deterministic=True)
    frozen = slice(0, 2)
    before = np.abs(plain - targets)[:, frozen].mean()
    after = np.abs(guided - targets)[:, frozen].mean()
    assert after < 0.75 * before


def test_bad_targets_and_weights_are_refused():
    agent = trained_point_agent("CotAgent")
    window = np.zeros((2, 2), dtype=np.float32)
    target = np.zeros((agent.horizon, 2), dtype=np.float32)
    with pytest.raises(ValueError, match="target must be"):
        agent.predict_inpainted(window, target[:2], WEIGHTS)
    with pytest.raises(ValueError, match="weights must be"):
        agent.predict_inpainted(window, target, WEIGHTS[:2])
    with pytest.raises(ValueError, match="weights must be in \\[0, 1\\], got values in"):
        agent.predict_inpainted(window, target, 2 * WEIGHTS)

"""A seeded `learn` is reproducible, whether batches are built in workers or in-process."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from agent_test_utils import (
    assert_identical_training_state,
    make_agent,
    random_episodes,
    training_state,
)

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent
from agents.common.batches import batch_loader
from agents.data import Demonstrations


def run(agent_cls: type[BaseAgent], policy: str, seed: int, num_workers: int = 0) -> BaseAgent:
    agent = make_agent(agent_cls, policy, seed=seed, num_workers=num_workers, batch_size=8)
    episodes = random_episodes(images=policy == "CnnUnetPolicy")
    return agent.learn(episodes, n_steps=3, progress_bar=False)


@pytest.mark.parametrize(
    ("agent_cls", "policy"),
    [
        (CotAgent, "MlpPolicy"),
        (CotAgent, "UnetPolicy"),
        (DiffusionAgent, "UnetPolicy"),
        (CotAgent, "CnnUnetPolicy"),  # random crops come from torch's seeded generator
    ],
)
def test_two_seeded_runs_give_identical_weights(agent_cls: type[BaseAgent], policy: str) -> None:
    first = run(agent_cls, policy, seed=3)
    assert_identical_training_state(first, run(agent_cls, policy, seed=3), optimizer=False)
    other = training_state(run(agent_cls, policy, seed=4), optimizer=False)
    assert any(
        not torch.equal(v, other[k]) for k, v in training_state(first, optimizer=False).items()
    )


@pytest.mark.parametrize("agent_cls", [CotAgent, DiffusionAgent])
def test_worker_and_in_process_batches_are_identical(agent_cls: type[BaseAgent]) -> None:
    agent = make_agent(agent_cls, batch_size=8)
    windows = agent._setup(Demonstrations.from_dataset(random_episodes()))
    builder = agent._batch_builder(windows)
    in_process = list(batch_loader(builder, seed=11, start=0, stop=6, num_workers=0))
    # Two workers interleave their batches back into order.
    for workers in (1, 2):
        in_workers = list(batch_loader(builder, seed=11, start=0, stop=6, num_workers=workers))
        assert len(in_workers) == len(in_process) == 6
        for a, b in zip(in_process, in_workers, strict=True):
            flat_a, flat_b = _flatten(a), _flatten(b)
            assert flat_a.keys() == flat_b.keys()
            for key in flat_a:
                torch.testing.assert_close(flat_a[key], flat_b[key], rtol=0, atol=0, msg=key)
    # Batches differ from each other (the per-batch generator really is per batch).
    assert not torch.equal(in_process[0]["actions"], in_process[1]["actions"])


@pytest.mark.parametrize("policy", ["UnetPolicy", "CnnUnetPolicy"])
def test_learn_with_a_worker_gives_the_in_process_weights(policy: str) -> None:
    in_process, in_worker = run(CotAgent, policy, 5, 0), run(CotAgent, policy, 5, 1)
    assert_identical_training_state(in_process, in_worker, optimizer=False)


def _flatten(batch: dict, prefix: str = "") -> dict[str, torch.Tensor]:
    out = {}
    for key, value in batch.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}/"))
        else:
            out[prefix + key] = torch.as_tensor(np.asarray(value))
    return out


def test_seed_noise_makes_predictions_independent_of_earlier_ones() -> None:
    agent = run(CotAgent, "MlpPolicy", seed=3)
    windows = np.zeros((4, agent.n_obs_steps, *agent.obs_shapes["obs"]), np.float32)
    agent.seed_noise(7)
    first = agent.predict_chunks(windows)
    assert not np.array_equal(agent.predict_chunks(windows), first)  # the stream moved on
    agent.seed_noise(7)
    np.testing.assert_array_equal(agent.predict_chunks(windows), first)
    agent.seed_noise(8)
    assert not np.array_equal(agent.predict_chunks(windows), first)
    agent.seed_noise()  # the agent's own seed
    own = agent.predict_chunks(windows)
    agent.seed_noise(agent.seed)
    np.testing.assert_array_equal(agent.predict_chunks(windows), own)

"""`agents.load` picks the agent class from the archive; `agents` never imports `cot_gym`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import agents
from agents import CotAgent, DiffusionAgent


@pytest.mark.parametrize("agent_cls", [CotAgent, DiffusionAgent])
def test_agents_load_round_trips_both_agent_kinds(agent_cls, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    episodes = [
        {"observations": rng.standard_normal((21, 3)), "actions": rng.standard_normal((20, 2))}
        for _ in range(2)
    ]
    extra = {"nfe": 4, "num_train_timesteps": 8} if agent_cls is DiffusionAgent else {}
    agent = agent_cls("MlpPolicy", horizon=4, n_obs_steps=2, n_action_steps=2, batch_size=8,
                      seed=0, verbose=0, device="cpu", policy_kwargs={"hidden_dim": 16},
                      **extra)  # fmt: skip
    agent.learn(episodes, n_steps=3, progress_bar=False)
    loaded = agents.load(agent.save(tmp_path / "agent.zip"), device="cpu")
    assert type(loaded) is agent_cls and loaded.config == agent.config
    obs = rng.standard_normal((2, 3)).astype(np.float32)
    np.testing.assert_array_equal(
        loaded.predict(obs, deterministic=True)[0], agent.predict(obs, deterministic=True)[0]
    )


def test_import_agents_loads_no_cot_gym_module() -> None:
    code = (
        "import sys, agents, agents.cot_agent, agents.diffusion_agent;"
        "agents.load, agents.CotAgent, agents.DiffusionAgent;"
        "print([m for m in sys.modules if m == 'cot_gym' or m.startswith('cot_gym.')])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"

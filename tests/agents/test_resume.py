"""A run split over several `learn` calls, or saved and loaded between them, ends where one
uninterrupted `learn` ends: same weights, EMA and optimiser state, bit for bit on the CPU."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from agent_test_utils import assert_identical_training_state, make_agent, random_episodes

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent

CASES = [
    (CotAgent, "MlpPolicy", {"coupling": "cot", "n_clusters": 4}),
    (CotAgent, "MlpPolicy", {"coupling": "independent"}),
    (DiffusionAgent, "MlpPolicy", {}),
    (CotAgent, "CnnUnetPolicy", {"coupling": "cot", "n_clusters": 4}),  # random crops
]
IDS = ["cot", "cfm", "dp", "cot-pixels"]


def agent_for(case, total: int) -> BaseAgent:
    agent_cls, policy, kwargs = case
    return make_agent(agent_cls, policy, seed=3, batch_size=8, lr_warmup_steps=2,
                      lr_schedule_steps=total, **kwargs)  # fmt: skip


def assert_identical(a: BaseAgent, b: BaseAgent) -> None:
    assert_identical_training_state(a, b)
    assert a.num_timesteps == b.num_timesteps and a.ema.step == b.ema.step


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_split_learn_equals_one_learn(case) -> None:
    episodes = random_episodes(images=case[1] == "CnnUnetPolicy")
    whole = agent_for(case, 6).learn(episodes, 6, progress_bar=False)
    split = agent_for(case, 6).learn(episodes, 2, progress_bar=False)
    split.learn(episodes, 3, progress_bar=False, reset_num_timesteps=False)
    split.learn(episodes, 1, progress_bar=False, reset_num_timesteps=False)
    assert_identical(whole, split)


@pytest.mark.parametrize("case", CASES[:3], ids=IDS[:3])
def test_a_saved_and_loaded_run_continues_as_if_uninterrupted(case, tmp_path: Path) -> None:
    episodes = random_episodes()
    whole = agent_for(case, 6).learn(episodes, 6, progress_bar=False)
    agent_for(case, 6).learn(episodes, 4, progress_bar=False).save(tmp_path / "at4")
    resumed = case[0].load(tmp_path / "at4", device="cpu")
    resumed.learn(episodes, 2, progress_bar=False, reset_num_timesteps=False)
    assert_identical(whole, resumed)


def test_a_run_without_a_fixed_schedule_continues_its_first_calls_schedule(tmp_path) -> None:
    episodes = random_episodes()
    case = (CotAgent, "MlpPolicy", {"coupling": "cot", "n_clusters": 4})
    whole = agent_for(case, None).learn(episodes, 5, progress_bar=False)
    agent_for(case, None).learn(episodes, 5, progress_bar=False).save(tmp_path / "done")
    # A finished run extends only with an explicit new length (a load override).
    resumed = CotAgent.load(tmp_path / "done", device="cpu")
    with pytest.raises(ValueError, match="lr_schedule_steps"):
        resumed.learn(episodes, 1, progress_bar=False, reset_num_timesteps=False)
    assert resumed.num_timesteps == 5 and resumed.ema.step == whole.ema.step
    extended = CotAgent.load(tmp_path / "done", device="cpu", lr_schedule_steps=8)
    extended.learn(episodes, 3, progress_bar=False, reset_num_timesteps=False)
    assert extended.num_timesteps == 8


def test_reset_num_timesteps_starts_a_new_run_from_the_trained_weights() -> None:
    episodes = random_episodes()
    agent = make_agent(CotAgent, seed=0, batch_size=8).learn(episodes, 4, progress_bar=False)
    before = {k: v.clone() for k, v in agent.policy.state_dict().items()}
    agent.learn(episodes, 2, progress_bar=False)
    assert agent.num_timesteps == 2 and agent.ema.step == 6
    assert any(not torch.equal(before[k], v) for k, v in agent.policy.state_dict().items())


def test_learn_leaves_the_callers_torch_generator_alone() -> None:
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    make_agent(CotAgent, "CnnUnetPolicy", seed=0, batch_size=4, n_clusters=2).learn(
        random_episodes(images=True), 2, progress_bar=False
    )
    # The agent seeds its weights from its own seed at construction; training draws nothing
    # from the caller's generator.
    torch.manual_seed(123)
    torch.testing.assert_close(torch.rand(3), expected)


def test_a_save_cleans_the_temporary_files_a_killed_save_left(tmp_path: Path) -> None:
    agent = make_agent(CotAgent, seed=0, batch_size=8).learn(
        random_episodes(), 1, progress_bar=False
    )
    stale = [tmp_path / ".model.zip.k1ll3d.tmp", tmp_path / ".model.zip.x.tmp"]
    for path in stale:
        path.write_bytes(b"half an archive")
    other = tmp_path / ".other.zip.x.tmp"
    other.write_bytes(b"another archive's")
    agent.save(tmp_path / "model.zip")
    assert not any(path.exists() for path in stale) and other.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.zip.x.tmp", "model.zip"]

"""`agents.flow.reflow`: a student trained on its teacher's own (noise, chunk) pairs takes
one Euler step to where the teacher's exact ODE goes, and the teacher is left as it was."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from agent_test_utils import make_agent, random_episodes

from agents import CotAgent
from agents.common.observations import check_obs, normalize_obs
from agents.flow.reflow import reflow
from agents.flow.straightness import chunk_straightness

NET = {"hidden_dim": 64, "n_blocks": 2, "time_embed_dim": 16}


def two_mode_episodes(n_episodes: int = 16, length: int = 12) -> list[dict[str, np.ndarray]]:
    """Every observation the same, every action +0.8 or -0.8 by episode: two modes the
    observation cannot tell apart, so an independent-coupling flow must curve to reach them."""
    episodes = []
    for i in range(n_episodes):
        sign = 1.0 if i % 2 else -1.0
        actions = np.full((length, 2), 0.8 * sign, np.float32)
        actions[:, 1] *= -1.0  # two corners of the action square, not one line
        obs = np.zeros((length + 1, 3), np.float32)
        episodes.append({"observations": obs, "actions": actions})
    return episodes


def teacher() -> CotAgent:
    agent = make_agent(CotAgent, coupling="independent", batch_size=64, policy_kwargs=NET,
                       learning_rate=3e-3, ema=False)  # fmt: skip
    return agent.learn(two_mode_episodes(), n_steps=400, progress_bar=False)


def windows(n: int) -> np.ndarray:
    return np.zeros((n, 2, 3), np.float32)


def endpoints(agent: CotAgent, solver: str, nfe: int, noise: torch.Tensor) -> torch.Tensor:
    """The agent's normalised chunks from ``noise`` at the all-zero observation."""
    obs, _ = check_obs(windows(len(noise)), agent.obs_shapes, agent.n_obs_steps)
    model = agent.inference_model
    agent.solver, agent.nfe = solver, nfe
    with torch.no_grad():
        cond = model.encode(normalize_obs(obs, agent.obs_normalizers, agent.image_keys, "cpu"))
        return agent._sample(model, cond, noise)


def test_student_one_euler_step_lands_where_the_teachers_ode_goes():
    slow = teacher()
    before = {k: v.clone() for k, v in slow.policy.state_dict().items()}
    student = reflow(slow, two_mode_episodes(), 800, solver="rk4", nfe=16)

    curved = chunk_straightness(slow, windows(128), seed=3).distance
    straight = chunk_straightness(student, windows(128), seed=3).distance
    assert curved > 0.2  # one Euler step of the teacher lands between the modes
    assert straight < curved / 3

    # The student's one step from a noise lands on the teacher's many-step chunk.
    noise = torch.randn(128, 4, 2, generator=torch.Generator().manual_seed(5))
    target = endpoints(slow, "rk4", 16, noise)
    one_step = endpoints(student, "euler", 1, noise)
    teacher_one_step = endpoints(slow, "euler", 1, noise)
    gap = (one_step - target).pow(2).mean().sqrt()
    assert gap < (teacher_one_step - target).pow(2).mean().sqrt() / 3

    # The teacher is untouched, and the student keeps the teacher's settings.
    for name, value in slow.policy.state_dict().items():
        torch.testing.assert_close(value, before[name], rtol=0, atol=0)
    assert student.coupling_name == "independent" and student.reflow_teacher is None
    assert student.num_timesteps == 800 and student.horizon == slow.horizon


def test_reflow_refuses_an_untrained_or_prefix_teacher_and_a_bad_sampler():
    with pytest.raises(ValueError, match="trained teacher"):
        reflow(make_agent(CotAgent), random_episodes(), 2)
    prefixed = make_agent(CotAgent, prefix_rows=2).learn(random_episodes(), 2, progress_bar=False)
    with pytest.raises(ValueError, match="prefix-conditioned"):
        reflow(prefixed, random_episodes(), 2)
    trained = make_agent(CotAgent).learn(random_episodes(), 2, progress_bar=False)
    with pytest.raises(ValueError, match="midpoint"):
        reflow(trained, random_episodes(), 2, solver="midpoint", nfe=3)


def test_a_cot_teachers_student_keeps_its_clusters_and_fits_no_conditions(monkeypatch):
    """Reflow pairs every row with its own noise: a COT teacher's conditions (even grouped
    ``rows_per_cluster``) are not computed (on images, a PCA pass over every frame), and its
    clusters are saved unchanged."""
    cot = make_agent(CotAgent, coupling="cot", rows_per_cluster=4)
    cot.learn(random_episodes(), 2, progress_bar=False)
    centers = cot.discretizer.centroids_.copy()

    def computed(self, windows):
        raise AssertionError("reflow computed COT conditions")

    monkeypatch.setattr(CotAgent, "condition_features", computed)
    student = reflow(cot, random_episodes(), 2, solver="euler", nfe=2)
    assert student.coupling_name == "cot"
    np.testing.assert_array_equal(student.discretizer.centroids_, centers)

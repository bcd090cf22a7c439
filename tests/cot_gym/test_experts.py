"""Scripted experts: they solve their tasks, and the maze expert takes both routes."""

import pytest

from cot_gym.tasks import get_task, list_tasks


def _success_rate(name, seeds, obs_mode=None):
    spec = get_task(name)
    env = spec.make_env(obs_mode)
    wins, experts = 0, []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        expert = spec.make_expert(env, seed=seed)
        expert.reset(obs, info)
        for _ in range(spec.max_episode_steps):
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            if terminated or truncated:
                break
        wins += spec.is_success(info)
        experts.append(expert)
    env.close()
    return wins / len(seeds), experts


@pytest.mark.parametrize("name", ["fetch-push", "fetch-pick-place", "pointmaze-medium"])
def test_expert_solves_ten_seeds(name):
    rate, _ = _success_rate(name, range(100, 110))
    assert rate == 1.0


@pytest.mark.parametrize("name", ["pointmaze-medium", "pointmaze-large"])
def test_maze_expert_takes_both_routes_across_seeds(name):
    _, experts = _success_rate(name, range(12))
    # Which side of the wall island a path passes: its cells after the shared start.
    routes = {frozenset(e.path[3:-3]) for e in experts}
    assert len(routes) >= 2


def test_experts_read_the_simulator_so_pixel_modes_work(mujoco_rendering):
    rate, _ = _success_rate("fetch-reach", range(3), obs_mode="pixels")
    assert rate == 1.0


def test_maze_expert_is_reproducible_per_seed():
    _, first = _success_rate("pointmaze-large", [5, 6])
    _, again = _success_rate("pointmaze-large", [5, 6])
    assert [e.path for e in first] == [e.path for e in again]


@pytest.mark.slow
@pytest.mark.parametrize("name", list_tasks())
def test_expert_reaches_95_percent_on_100_seeds(name):
    if name == "pusht":
        pytest.importorskip("cot_gym.experts.pusht")
    rate, _ = _success_rate(name, range(100))
    assert rate >= 0.95, f"{name}: {rate:.0%}"

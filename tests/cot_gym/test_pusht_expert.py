"""PushTExpert: solves push-T from seeded starts, within the step limit, in both rotation
directions. Its CPU time per demo is measured by ``benchmarks/pusht_expert.py``, not here."""

from __future__ import annotations

import doctest
import math

import gymnasium as gym
import numpy as np
import pytest

import cot_gym  # noqa: F401  (registers cot_gym/PushT-v0)
from cot_gym.experts import pusht
from cot_gym.experts.base import Expert
from cot_gym.experts.pusht import PushTExpert

# A start whose block angle is 180 degrees from the goal angle.
HALF_TURN = [100.0, 100.0, 300.0, 300.0, math.pi / 4 + math.pi]


def run_episode(expert: PushTExpert, env: gym.Env, seed=None, options=None) -> dict:
    """Roll one episode out; return success, length and net block rotation."""
    obs, info = env.reset(seed=seed, options=options)
    expert.reset(obs, info)
    start_angle, actions = info["block_pose"][2], []
    terminated = truncated = False
    while not (terminated or truncated):
        actions.append(expert.act(obs))
        assert env.action_space.contains(actions[-1])
        obs, _, terminated, truncated, info = env.step(actions[-1])
    return {
        "success": info["is_success"], "steps": len(actions),
        "rotation": info["block_pose"][2] - start_angle,
        "actions": np.array(actions),
    }  # fmt: skip


def test_follows_the_expert_protocol() -> None:
    env = gym.make("cot_gym/PushT-v0")
    assert isinstance(PushTExpert(env, seed=0), Expert)


@pytest.mark.parametrize("obs_type", ["state", "pixels_agent_pos"])
def test_solves_seeded_starts_within_the_step_limit(obs_type: str) -> None:
    env = gym.make("cot_gym/PushT-v0", obs_type=obs_type)
    seeds = [0, 1, 2] if obs_type == "state" else [3]
    results = [run_episode(PushTExpert(env, seed=s), env, seed=s) for s in seeds]
    assert all(r["success"] and r["steps"] < 300 for r in results)


@pytest.mark.parametrize(("rotation", "sign"), [("ccw", 1.0), ("cw", -1.0)])
def test_fixed_rotation_direction_turns_that_way_and_succeeds(rotation: str, sign: float) -> None:
    env = gym.make("cot_gym/PushT-v0")
    expert = PushTExpert(env, seed=0, rotation=rotation)
    result = run_episode(expert, env, options={"reset_to_state": HALF_TURN})
    assert result["success"] and expert.rotation_direction == rotation
    assert sign * result["rotation"] > math.radians(150)


def test_random_rotation_picks_both_directions_on_large_errors() -> None:
    env = gym.make("cot_gym/PushT-v0")
    obs, info = env.reset(options={"reset_to_state": HALF_TURN})
    chosen = set()
    for seed in range(16):
        expert = PushTExpert(env, seed=seed, rotation="random")
        expert.reset(obs, info)
        chosen.add(expert.rotation_direction)
    assert chosen == {"cw", "ccw"}
    obs, info = env.reset(options={"reset_to_state": [100, 100, 300, 300, math.pi / 4 + 0.5]})
    expert.reset(obs, info)
    assert expert.rotation_direction == "shortest"  # small errors never take the long way


def test_same_seed_same_demo_and_temperature_varies_it() -> None:
    env = gym.make("cot_gym/PushT-v0")
    first = run_episode(PushTExpert(env, seed=5), env, seed=4)["actions"]
    again = run_episode(PushTExpert(env, seed=5), env, seed=4)["actions"]
    other = run_episode(PushTExpert(env, seed=6, temperature=2.0), env, seed=4)["actions"]
    np.testing.assert_array_equal(first, again)
    assert first.shape != other.shape or not np.array_equal(first, other)


def test_bad_arguments_raise_clear_errors() -> None:
    env = gym.make("cot_gym/PushT-v0")
    with pytest.raises(ValueError, match=r"rotation must be one of .*'cw'.* got 'left'"):
        PushTExpert(env, rotation="left")
    with pytest.raises(ValueError, match="temperature must be >= 0"):
        PushTExpert(env, temperature=-1.0)
    with pytest.raises(TypeError, match="needs a PushTEnv, got CartPoleEnv"):
        PushTExpert(gym.make("CartPole-v1"))


def test_docstring_example_runs() -> None:
    assert doctest.testmod(pusht).failed == 0


@pytest.mark.slow
def test_solves_95_of_100_seeded_starts() -> None:
    env = gym.make("cot_gym/PushT-v0")
    results = [run_episode(PushTExpert(env, seed=s), env, seed=s) for s in range(100)]
    assert np.mean([r["success"] for r in results]) >= 0.95

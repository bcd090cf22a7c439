"""The custom push-T environment: API, reset, scoring, rendering and fidelity to gym-pusht."""

from __future__ import annotations

import doctest
import math
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cot_gym  # noqa: F401  (registers cot_gym/PushT-v0)
from cot_gym.envs import pusht
from cot_gym.envs.pusht import GOAL_POSE, OBS_TYPES, T_KEYPOINTS, PushTEnv, pose_to_world

REFERENCE = Path(__file__).parent / "fixtures" / "pusht_reference.npz"
# check_env recommends a [-1, 1] action Box; push-T keeps gym-pusht's pixel-unit actions.
ACTION_BOX_ADVICE = "we recommend using a symmetric and normalized space"


def start_on_goal() -> list[float]:
    """A reset_to_state that lands the block origin exactly on the goal pose."""
    x, y, a = GOAL_POSE
    return [60.0, 60.0, x - 45 * math.sin(a), y - 45 + 45 * math.cos(a), a]


@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_check_env_passes_in_every_obs_mode(obs_type: str) -> None:
    env = gym.make("cot_gym/PushT-v0", obs_type=obs_type).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    unexpected = [str(w.message) for w in caught if ACTION_BOX_ADVICE not in str(w.message)]
    assert unexpected == []


@pytest.mark.parametrize("obs_type", ["state", "keypoints"])
def test_every_start_lies_in_the_observation_space(obs_type: str) -> None:
    # Seed 100060 (an evaluation seed) spawns the block against a wall: a keypoint at 516 px.
    env = PushTEnv(obs_type=obs_type)
    outside = [s for s in range(100_000, 100_200) if not env.observation_space.contains(
        env.reset(seed=s)[0])]  # fmt: skip
    assert outside == []


@pytest.mark.parametrize("obs_type", OBS_TYPES)
def test_same_seed_same_start_and_observation(obs_type: str) -> None:
    env_a, env_b = PushTEnv(obs_type=obs_type), PushTEnv(obs_type=obs_type)
    obs_a, _ = env_a.reset(seed=7)
    obs_b, _ = env_b.reset(seed=7)
    flat = gym.spaces.flatten
    np.testing.assert_array_equal(flat(env_a.observation_space, obs_a),
                                  flat(env_b.observation_space, obs_b))  # fmt: skip
    assert env_a.get_sim_state() == env_b.get_sim_state()
    env_b.reset(seed=8)
    assert env_a.get_sim_state() != env_b.get_sim_state()


def test_registered_env_truncates_at_300_steps() -> None:
    env = gym.make("cot_gym/PushT-v0")
    env.reset(seed=0)
    far = np.array([20.0, 20.0], dtype=np.float32)
    for step in range(1, 302):  # noqa: B007  (the last value is asserted on)
        _, _, terminated, truncated, _ = env.step(far)
        if terminated or truncated:
            break
    assert (step, truncated) == (300, True)


def test_reset_to_state_sets_position_then_angle_about_the_centre_of_gravity() -> None:
    env = PushTEnv()
    x, y, a = 200.0, 150.0, 1.0
    obs, info = env.reset(options={"reset_to_state": [100.0, 400.0, x, y, a]})
    expected = [100.0, 400.0, x + 45 * math.sin(a), y + 45 - 45 * math.cos(a), a]
    np.testing.assert_allclose(obs, expected, atol=1e-9)
    assert info["is_success"] is False


def test_observed_angle_is_taken_mod_two_pi() -> None:
    obs, info = PushTEnv().reset(options={"reset_to_state": [100, 100, 300, 300, -2.0]})
    assert obs[4] == pytest.approx(2 * math.pi - 2.0)
    assert info["block_pose"][2] == pytest.approx(-2.0)


def test_coverage_is_one_on_the_goal_and_zero_far_away() -> None:
    env = PushTEnv()
    env.reset(seed=0)
    assert env.coverage(GOAL_POSE) == pytest.approx(1.0)
    assert env.coverage([100.0, 400.0, 0.0]) == 0.0
    assert 0.0 < env.coverage(GOAL_POSE + np.array([10.0, 0.0, 0.0])) < 0.95


def test_block_on_goal_succeeds_with_full_reward() -> None:
    env = PushTEnv()
    _, info = env.reset(options={"reset_to_state": start_on_goal()})
    assert info["is_success"] is False  # reset never reports success, as in gym-pusht
    _, reward, terminated, truncated, info = env.step(np.array([60.0, 60.0]))
    assert (reward, terminated, truncated) == (1.0, True, False)
    assert info["is_success"] and info["coverage"] == pytest.approx(1.0)


def test_reward_is_coverage_over_threshold_clipped() -> None:
    env = PushTEnv()
    start = start_on_goal()
    start[2] += 12.0
    env.reset(options={"reset_to_state": start})
    _, reward, terminated, _, info = env.step(np.array([60.0, 60.0]))
    assert 0.0 < info["coverage"] < 0.95 and not terminated
    assert reward == pytest.approx(info["coverage"] / 0.95)


def test_keypoints_follow_the_block_pose() -> None:
    env = PushTEnv(obs_type="keypoints")
    obs, info = env.reset(seed=3)
    assert obs.shape == (20,) and obs.dtype == np.float64
    expected = pose_to_world(T_KEYPOINTS, info["block_pose"])
    np.testing.assert_allclose(obs[:18].reshape(9, 2), expected)
    np.testing.assert_allclose(obs[18:], info["pos_agent"])


def test_pixels_show_goal_block_and_pusher_where_they_are() -> None:
    env = PushTEnv(obs_type="pixels_agent_pos")
    obs, info = env.reset(options={"reset_to_state": [400, 100, 120, 380, 0.3]})
    pixels = obs["pixels"]
    assert pixels.shape == (96, 96, 3) and pixels.dtype == np.uint8
    np.testing.assert_array_equal(obs["agent_pos"], [400, 100])

    def colour_at(xy: np.ndarray) -> np.ndarray:
        col, row = (np.asarray(xy) * 96 / 512).astype(int)
        return pixels[row, col]

    np.testing.assert_array_equal(colour_at([400, 100]), [65, 105, 225])  # pusher, row = y
    goal_centre = pose_to_world(np.array([[0.0, 15.0]]), GOAL_POSE)[0]
    np.testing.assert_array_equal(colour_at(goal_centre), [144, 238, 144])
    block_centre = pose_to_world(np.array([[0.0, 15.0]]), info["block_pose"])[0]
    np.testing.assert_array_equal(colour_at(block_centre), [119, 136, 153])


def test_render_at_any_size() -> None:
    env = PushTEnv(visualization_width=123, visualization_height=77)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (77, 123, 3) and frame.dtype == np.uint8
    assert PushTEnv(obs_type="pixels", observation_width=64, observation_height=48
                    ).reset(seed=0)[0].shape == (48, 64, 3)  # fmt: skip


def test_bad_arguments_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match=r"obs_type must be one of .*'state'.* got 'rgb'"):
        PushTEnv(obs_type="rgb")
    with pytest.raises(ValueError, match="render_mode"):
        PushTEnv(render_mode="human")
    env = PushTEnv()
    with pytest.raises(ValueError, match=r"reset_to_state must be 5 finite numbers"):
        env.reset(options={"reset_to_state": [1, 2, 3]})
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2,\).*got \(3,\)"):
        env.step(np.zeros(3))


def test_sim_state_round_trip_replays_the_same_push() -> None:
    env = PushTEnv()
    env.reset(options={"reset_to_state": [250, 460, 256, 300, 0.0]})
    saved = env.get_sim_state()
    for _ in range(5):
        env.sim_step(np.array([256.0, 300.0]))  # straight into the stem
    pushed = env.block_pose
    env.set_sim_state(saved)
    for _ in range(5):
        env.sim_step(np.array([256.0, 300.0]))
    assert np.linalg.norm(pushed[:2] - saved.block_pos) > 5  # the block did move
    # Contact warm-starting is not part of the snapshot: replays agree to ~1e-3 px.
    np.testing.assert_allclose(env.block_pose, pushed, atol=1e-2)


def test_block_pose_follows_gym_pusht_over_50_steps_with_contacts() -> None:
    """Replay trajectories recorded from gym-pusht 0.1.8 on pymunk 6 (see fixtures/)."""
    ref = np.load(REFERENCE)
    assert ref["actions"].shape[1] == 50 and (ref["n_contacts"] > 0).mean() > 0.5
    env = PushTEnv()
    worst_xy, worst_angle = 0.0, 0.0
    for start, actions, poses, agents in zip(
        ref["starts"], ref["actions"], ref["block_poses"], ref["agent_pos"], strict=True
    ):
        _, info = env.reset(options={"reset_to_state": start})
        trace, agent_trace = [info["block_pose"]], [info["pos_agent"]]
        for action in actions:
            _, _, _, _, info = env.step(action)
            trace.append(info["block_pose"])
            agent_trace.append(info["pos_agent"])
        trace = np.array(trace)
        worst_xy = max(worst_xy, np.abs(trace[:, :2] - poses[:, :2]).max())
        worst_angle = max(worst_angle, np.abs(trace[:, 2] - poses[:, 2]).max())
        np.testing.assert_allclose(agent_trace, agents, atol=1e-6)
    assert worst_xy < 2.0, f"block drifted {worst_xy:.3f} px from gym-pusht"
    assert worst_angle < math.radians(1.0)


def steps_per_second(n_steps: int) -> float:
    """Env steps per CPU second in ``state`` mode, the pusher kept pushing the block."""
    env = PushTEnv()
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    start = time.process_time()
    for n in range(1, n_steps + 1):
        _, _, terminated, _, _ = env.step(env.block_pose[:2] + rng.normal(0, 30, 2))
        if terminated or n % 300 == 0:
            env.reset(seed=n)
    return n_steps / (time.process_time() - start)


def test_state_mode_is_fast() -> None:
    # Half the target, on a short run: the default suite shares its cores.
    assert steps_per_second(600) >= 1000


@pytest.mark.slow
def test_state_mode_runs_at_least_2000_steps_per_second() -> None:
    assert steps_per_second(5000) >= 2000


def test_docstring_example_runs() -> None:
    assert doctest.testmod(pusht).failed == 0

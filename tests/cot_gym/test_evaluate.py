"""The evaluation harness: vectorised runs equal sequential ones seed by seed."""

import dataclasses
import functools
import json

import imageio.v3 as iio
import numpy as np
import pytest

from cot_gym.evaluate import EvalResult, evaluate, results_table
from cot_gym.tasks import get_task, make_env
from cot_gym.wrappers import ActionChunk


class RampedReach:
    """P-control of Fetch Reach from its flat obs (gripper xyz first, goal xyz last) whose gain
    ramps up with the step count of the episode, kept per env in ``state`` as a policy with
    history would. The ramp makes results depend on ``episode_start`` clearing that state at
    the right rows, so vectorised and sequential runs agree only if it does."""

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        obs = np.asarray(obs)
        steps = np.zeros(len(obs), dtype=int) if state is None else state.copy()
        steps[episode_start] = 0
        gain = np.minimum(0.5 + 0.5 * steps, 4.0)[:, None]
        xyz = np.clip(gain * (obs[:, -3:] - obs[:, :3]), -1, 1)
        return np.hstack([xyz, np.zeros((len(obs), 1))]).astype(np.float32), steps + 1


class ReachChunks:
    """Fetch Reach P-control through ``ActionChunk``: obs (n_envs, n_obs_steps, 13) ->
    chunk (n_envs, horizon, 4) repeating the action for the latest observation."""

    horizon = 4

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        last = np.asarray(obs)[:, -1]
        xyz = np.clip(4 * (last[:, 10:13] - last[:, :3]), -1, 1)
        action = np.hstack([xyz, np.zeros((len(last), 1))]).astype(np.float32)
        return np.repeat(action[:, None], self.horizon, axis=1), state


def _chunked_reach():
    return ActionChunk(make_env("fetch-reach"), horizon=4, n_obs_steps=2, n_action_steps=2)


SEEDS = [4, 0, 7, 2, 9]


def test_vectorised_equals_sequential_per_seed():
    vectorised = evaluate(RampedReach(), "fetch-reach", seeds=SEEDS, n_envs=2)
    sequential = evaluate(RampedReach(), "fetch-reach", seeds=SEEDS, n_envs=1)
    assert [e.seed for e in vectorised.episodes] == SEEDS
    assert vectorised.episodes == sequential.episodes
    assert vectorised.trajectory_variance == pytest.approx(sequential.trajectory_variance)
    assert len({e.length for e in vectorised.episodes}) > 1  # the slots really desynchronise


def test_action_chunk_env_counts_env_steps():
    vectorised = evaluate(ReachChunks(), _chunked_reach, seeds=SEEDS, n_envs=2)
    sequential = evaluate(ReachChunks(), _chunked_reach, seeds=SEEDS, n_envs=1)
    assert vectorised.episodes == sequential.episodes
    assert vectorised.success_rate == 1.0
    # Lengths are env steps, not chunks: the same count as a hand-run loop over the wrapper.
    env, policy = _chunked_reach(), ReachChunks()
    for episode in vectorised.episodes:
        obs, _ = env.reset(seed=episode.seed)
        steps, done = 0, False
        while not done:
            chunk, _ = policy.predict(obs[None])
            obs, _, terminated, truncated, info = env.step(chunk[0])
            steps, done = steps + info["n_env_steps"], terminated or truncated
        assert episode.length == steps


def test_summary_matches_episodes_and_round_trips_json(tmp_path):
    result = evaluate(RampedReach(), "fetch-reach", seeds=SEEDS, n_envs=1)
    assert result.success_rate == np.mean([e.success for e in result.episodes])
    assert result.mean_length == np.mean([e.length for e in result.episodes])
    assert result.predict_ms_median > 0 and result.predict_ms_p95 >= result.predict_ms_median
    saved = json.loads(result.save_json(tmp_path / "eval.json").read_text())
    assert saved["success_rate"] == result.success_rate
    assert len(saved["episodes"]) == len(SEEDS)
    table = results_table([result, result], ["cot", "cfm"])
    assert "success rate" in table and "trajectory variance" in table and "cfm" in table


def test_writes_a_gif_of_the_first_episodes(tmp_path, mujoco_rendering):
    result = evaluate(
        RampedReach(), "fetch-reach", seeds=[0, 1, 2], n_envs=2,
        video_path=tmp_path / "rollout.gif", n_video_episodes=1,
    )  # fmt: skip
    frames = iio.imread(result.video_path, index=None)
    assert frames.ndim == 4 and len(frames) == result.episodes[0].length + 1
    # Envs stepped in this process render only the recorded one: the same video.
    in_process = evaluate(
        RampedReach(), "fetch-reach", seeds=[0, 1, 2], n_envs=2, vectorization="sync",
        video_path=tmp_path / "in_process.gif", n_video_episodes=1,
    )  # fmt: skip
    np.testing.assert_array_equal(iio.imread(in_process.video_path, index=None), frames)


def test_bad_arguments_fail_clearly():
    with pytest.raises(ValueError, match="n_envs"):
        evaluate(RampedReach(), "fetch-reach", n_episodes=2, n_envs=0)
    with pytest.raises(ValueError, match="obs_mode"):
        evaluate(RampedReach(), functools.partial(make_env, "fetch-reach"), 2, obs_mode="state")
    with pytest.raises(ValueError, match="no seeds"):
        evaluate(RampedReach(), "fetch-reach", n_episodes=0)


def test_result_type():
    assert isinstance(evaluate(RampedReach(), "fetch-reach", seeds=[3], n_envs=2), EvalResult)


class HoldPusher:
    """push-T: keep the pusher where it is (state obs starts with the agent's xy)."""

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return np.asarray(obs)[:, :2].astype(np.float32), state


def test_pusht_reports_coverage_by_name():
    result = evaluate(HoldPusher(), "pusht", seeds=[0, 1], n_envs=1)
    assert result.score_name == "coverage"
    assert all(0.0 <= e.score <= 1.0 for e in result.episodes)
    # push-T's reward is clip(coverage / 0.95, 0, 1): the two are reported apart.
    for e in result.episodes:
        assert e.max_reward == pytest.approx(min(e.score / 0.95, 1.0))
    assert "mean max coverage" in result.table()


@pytest.mark.parametrize("vectorization", ["sync", "async"])
def test_a_changed_task_spec_runs_its_own_time_limit(vectorization):
    # A spec changed with dataclasses.replace travels to the env workers as itself, not as
    # the registered task of the same name (whose limit is 50 steps).
    short = dataclasses.replace(get_task("fetch-reach"), max_episode_steps=7)
    result = evaluate(RampedReach(), short, seeds=[0, 1], n_envs=2, vectorization=vectorization)
    assert [e.length for e in result.episodes] == [7, 7]

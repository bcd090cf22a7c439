"""What the real-time tests share: a short push-T and random-action demos of it."""

import dataclasses

import numpy as np

from cot_gym.tasks import get_task

#: push-T cut to 24 steps: episodes long enough for several chunks, short enough for CI.
TASK = dataclasses.replace(get_task("pusht"), max_episode_steps=24)


def random_pusht_episodes(n: int = 3, length: int = 20) -> list[dict[str, np.ndarray]]:
    """``n`` push-T episodes of ``length`` uniformly random pusher targets (seeds 0 ..)."""
    env = TASK.make_env()
    rng = np.random.default_rng(0)
    episodes = []
    for i in range(n):
        obs, _ = env.reset(seed=i)
        observations, actions = [obs], []
        for _ in range(length):
            action = rng.uniform(100, 400, 2).astype(np.float32)
            obs, *_ = env.step(action)
            observations.append(obs)
            actions.append(action)
        episodes.append({"observations": np.stack(observations), "actions": np.stack(actions)})
    return episodes

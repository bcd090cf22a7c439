"""Demonstration data: DP-style window indices and padding, T vs T+1 rows, dict observations."""

from __future__ import annotations

import numpy as np
import pytest

from agents.data import Demonstrations, WindowDataset, sequence_indices


def dp_create_indices(
    episode_ends: np.ndarray, horizon: int, n_obs_steps: int, n_action_steps: int
) -> np.ndarray:
    """Diffusion Policy's ``create_indices`` + ``sample_sequence`` padding, written out as rows.

    A sample starts at ``idx in [-pad_before, L - horizon + pad_after]`` with
    ``pad_before = n_obs_steps - 1`` and ``pad_after = n_action_steps - 1``; positions before
    the episode repeat its first row, positions after it its last row.
    """
    out, start = [], 0
    for end in episode_ends:
        length = end - start
        for idx in range(-(n_obs_steps - 1), length - horizon + n_action_steps):
            lo, hi = max(idx, 0), min(idx + horizon, length)
            rows = list(range(lo, hi))
            rows = [lo] * (lo - idx) + rows + [hi - 1] * (idx + horizon - hi)
            out.append([start + r for r in rows])
        start = end
    return np.asarray(out)


def test_indices_by_hand_at_episode_starts_and_ends() -> None:
    # Episodes of 5 and 3 steps; window = 1 past obs + the current one, chunk of 4.
    rows = sequence_indices(np.array([5, 8]), horizon=4, n_obs_steps=2, n_action_steps=2)
    expected = [
        [0, 0, 1, 2],  # anchor 0: the obs before the start repeats step 0
        [0, 1, 2, 3],
        [1, 2, 3, 4],
        [2, 3, 4, 4],  # the chunk runs past the end: the last action repeats
        [5, 5, 6, 7],  # second episode: padding never crosses into the first
        [5, 6, 7, 7],
    ]
    np.testing.assert_array_equal(rows, expected)


@pytest.mark.parametrize(
    ("horizon", "n_obs_steps", "n_action_steps"), [(16, 2, 8), (8, 1, 8), (4, 3, 2), (1, 1, 1)]
)
def test_indices_match_diffusion_policy_sampler(
    horizon: int, n_obs_steps: int, n_action_steps: int
) -> None:
    episode_ends = np.cumsum([30, 17, 25])
    rows = sequence_indices(episode_ends, horizon, n_obs_steps, n_action_steps)
    np.testing.assert_array_equal(
        rows, dp_create_indices(episode_ends, horizon, n_obs_steps, n_action_steps)
    )
    # Row n_obs_steps - 1 is the step the chunk is predicted at: never a padded row, so
    # each episode's anchors are its first steps in order, and a window never leaves it.
    episode = np.searchsorted(episode_ends, rows, side="right")
    assert (episode == episode[:, :1]).all()
    starts = np.r_[0, episode_ends[:-1]]
    for e, (start, end) in enumerate(zip(starts, episode_ends, strict=True)):
        anchors = rows[episode[:, 0] == e, n_obs_steps - 1]
        np.testing.assert_array_equal(anchors, np.arange(start, start + len(anchors)))
        assert start + len(anchors) <= end


def test_episode_shorter_than_the_chunk_still_gives_one_padded_sample() -> None:
    rows = sequence_indices(np.array([2, 3]), horizon=16, n_obs_steps=2, n_action_steps=8)
    np.testing.assert_array_equal(rows, [[0, 0] + [1] * 14, [2] * 16])


def test_window_batch_pads_observations_and_actions_at_the_edges() -> None:
    # Observation and action values equal their step index, so a batch shows its rows.
    steps = np.arange(5, dtype=np.float32)
    demos = Demonstrations.from_dataset(
        [{"observations": steps[:, None], "actions": np.stack([steps, -steps], 1)}]
    )
    windows = WindowDataset(demos, horizon=4, n_obs_steps=2, n_action_steps=2)
    batch = windows.batch(np.array([0, 3]))
    obs = windows.obs_normalizers["obs"].unnormalize(batch["obs"]["obs"])
    actions = windows.action_normalizer.unnormalize(batch["actions"])
    np.testing.assert_allclose(obs[..., 0], [[0, 0], [2, 3]], atol=1e-6)
    np.testing.assert_allclose(actions[..., 0], [[0, 0, 1, 2], [2, 3, 4, 4]], atol=1e-6)
    np.testing.assert_allclose(actions[..., 1], -actions[..., 0], atol=1e-6)
    assert batch["obs"]["obs"].dtype == np.float32 and batch["actions"].dtype == np.float32


def test_t_plus_one_observation_rows_drop_the_final_observation() -> None:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(11, 3)).astype(np.float32)
    actions = rng.normal(size=(10, 2)).astype(np.float32)
    with_final = Demonstrations.from_dataset([{"observations": obs, "actions": actions}])
    without = Demonstrations.from_dataset([{"observations": obs[:10], "actions": actions}])
    np.testing.assert_array_equal(with_final.observations["obs"], obs[:10])
    np.testing.assert_array_equal(with_final.observations["obs"], without.observations["obs"])
    np.testing.assert_array_equal(with_final.episode_ends, [10])
    with pytest.raises(ValueError, match=r"12 rows for 10 actions; expected 10 or 11"):
        Demonstrations.from_dataset([{"observations": obs[[0, *range(11)]], "actions": actions}])


def test_dict_observations_are_flattened_and_windowed_per_key() -> None:
    rng = np.random.default_rng(1)
    episodes = [
        {
            "observations": {
                "agent": {"pos": rng.normal(size=(n + 1, 2)), "vel": rng.normal(size=(n + 1, 2))},
                "goal": rng.normal(size=(n + 1, 3)),
                "camera": rng.integers(0, 256, (n + 1, 8, 8, 3), dtype=np.uint8),
            },
            "actions": rng.normal(size=(n, 2)),
        }
        for n in (6, 9)
    ]
    demos = Demonstrations.from_dataset(episodes)
    assert demos.obs_shapes == {
        "agent/pos": (2,),
        "agent/vel": (2,),
        "goal": (3,),
        "camera": (8, 8, 3),
    }
    assert demos.image_keys == ["camera"]
    np.testing.assert_array_equal(demos.episode_ends, [6, 15])
    np.testing.assert_array_equal(
        demos.observations["goal"][6:], episodes[1]["observations"]["goal"][:9]
    )
    batch = WindowDataset(demos, horizon=4, n_obs_steps=2, n_action_steps=2).batch(np.arange(3))
    assert batch["obs"]["agent/pos"].shape == (3, 2, 2)
    assert batch["obs"]["camera"].shape == (3, 2, 3, 8, 8)  # CHW, float in [-1, 1]
    assert batch["obs"]["camera"].min() >= -1 and batch["obs"]["camera"].max() <= 1

    del episodes[1]["observations"]["goal"]
    with pytest.raises(KeyError, match="episode 1 has observation keys"):
        Demonstrations.from_dataset(episodes)


def test_bad_episodes_raise_clear_errors() -> None:
    obs, actions = np.zeros((4, 2), np.float32), np.zeros((3, 1), np.float32)
    with pytest.raises(KeyError, match=r"lacks \['actions'\]"):
        Demonstrations.from_dataset([{"observations": obs}])
    with pytest.raises(ValueError, match="no episodes"):
        Demonstrations.from_dataset([])
    with pytest.raises(ValueError, match="action dim 2, earlier episodes 1"):
        Demonstrations.from_dataset(
            [{"observations": obs, "actions": actions}, {"observations": obs, "actions": obs[:3]}]
        )
    bad = obs.copy()
    bad[2, 1] = np.nan
    with pytest.raises(
        ValueError, match=r"episode 0: observation 'obs' must be finite .*nan at row 2"
    ):
        Demonstrations.from_dataset([{"observations": bad, "actions": actions}])

"""collect_dataset and `cot-gym collect`: Minari round trip, seeds, dropping, atomic writes."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
from gymnasium import spaces

import cot_gym  # noqa: F401  (registers cot_gym/PushT-v0)
from cot_gym import collect as collect_module
from cot_gym.cli import main
from cot_gym.collect import collect_dataset
from cot_gym.experts.pusht import PushTExpert


class Parity(gym.Env):
    """Dict observations; the episode succeeds at step 3 when the reset seed is even."""

    observation_space = spaces.Dict(
        {"x": spaces.Box(-1.0, 1.0, (2,), np.float32), "t": spaces.Box(0, 10, (1,), np.int64)}
    )
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.even, self.t = seed % 2 == 0, 0
        return self._obs(), {"is_success": False}

    def _obs(self):
        x = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return {"x": x, "t": np.array([self.t])}

    def step(self, action):
        self.t += 1
        success = self.even and self.t == 3
        return self._obs(), float(success), success, self.t >= 5, {"is_success": success}


class Noise:
    """An expert acting at random from its seed."""

    def __init__(self, env: gym.Env, seed: int | None = None, fail_on: int | None = None):
        self.rng, self.fail_on = np.random.default_rng(seed), fail_on
        self.seed = seed

    def reset(self, observation, info) -> None:
        if self.seed == self.fail_on:
            raise KeyboardInterrupt  # as if the user stopped the collection here

    def act(self, observation) -> np.ndarray:
        return self.rng.uniform(-1, 1, 2)


def pusht_state() -> gym.Env:
    return gym.make("cot_gym/PushT-v0", obs_type="state")


def pusht_expert(env: gym.Env, seed: int | None) -> PushTExpert:
    return PushTExpert(env, seed=seed)


def test_pusht_round_trip_gives_the_rolled_out_arrays(tmp_path: Path, monkeypatch) -> None:
    result = collect_dataset(pusht_state, pusht_expert, 2, "cot_gym/pusht-test-v0",
                             seeds=[3, 11], info_keys=["coverage"], root=tmp_path,
                             progress=False)  # fmt: skip
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = minari.load_dataset("cot_gym/pusht-test-v0")
    assert dataset.total_episodes == 2 and result.kept_seeds == [3, 11]
    metadata = list(dataset.storage.get_episode_metadata([0, 1]))
    assert [m["seed"] for m in metadata] == [3, 11]

    env = pusht_state()
    for seed, episode in zip([3, 11], dataset.iterate_episodes(), strict=True):
        obs, info = env.reset(seed=seed)
        expert = pusht_expert(env, seed)
        expert.reset(obs, info)
        observations, actions, rewards, coverage = [obs], [], [], [info["coverage"]]
        terminated = truncated = False
        while not (terminated or truncated):
            actions.append(expert.act(obs))
            obs, reward, terminated, truncated, info = env.step(actions[-1])
            observations.append(obs)
            rewards.append(reward)
            coverage.append(info["coverage"])
        np.testing.assert_array_equal(episode.observations, observations)
        np.testing.assert_array_equal(episode.actions, actions)
        np.testing.assert_array_equal(episode.rewards, rewards)
        np.testing.assert_array_equal(episode.infos["coverage"], coverage)
        assert episode.terminations[-1] and not episode.terminations[:-1].any()


def test_pixel_dict_observations_round_trip_losslessly(tmp_path: Path) -> None:
    def make() -> gym.Env:
        return gym.make("cot_gym/PushT-v0", obs_type="pixels_agent_pos")

    result = collect_dataset(make, pusht_expert, 1, "pusht-pixels-v0", root=tmp_path,
                             progress=False)  # fmt: skip
    episode = next(result.dataset.iterate_episodes())
    env = make()
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(episode.observations["pixels"][0], obs["pixels"])
    obs, *_ = env.step(episode.actions[0])
    np.testing.assert_array_equal(episode.observations["pixels"][1], obs["pixels"])
    np.testing.assert_array_equal(episode.observations["agent_pos"][1], obs["agent_pos"])


def test_failed_episodes_are_dropped_and_counted(tmp_path: Path) -> None:
    result = collect_dataset(Parity, Noise, 5, "parity-v0", seeds=[0, 1, 2, 3, 4],
                             root=tmp_path, progress=False)  # fmt: skip
    assert (result.kept_seeds, result.dropped_seeds, result.n_dropped) == ([0, 2, 4], [1, 3], 2)
    assert result.dataset.total_episodes == 3
    episode = result.dataset[1]
    assert set(episode.observations) == {"x", "t"} and len(episode.observations["x"]) == 4

    kept_all = collect_dataset(Parity, Noise, 5, "parity-all-v0", keep_failed=True,
                               root=tmp_path, progress=False)  # fmt: skip
    assert kept_all.dataset.total_episodes == 5 and kept_all.dropped_seeds == []
    assert kept_all.success_seeds == [0, 2, 4]
    assert len(kept_all.dataset[1].actions) == 5 and kept_all.dataset[1].truncations[-1]


def test_same_seeds_same_data(tmp_path: Path) -> None:
    a = collect_dataset(Parity, Noise, 4, "a-v0", keep_failed=True, root=tmp_path, progress=False)
    b = collect_dataset(Parity, Noise, 4, "b-v0", keep_failed=True, root=tmp_path, progress=False)
    for ep_a, ep_b in zip(a.dataset.iterate_episodes(), b.dataset.iterate_episodes(), strict=True):
        np.testing.assert_array_equal(ep_a.actions, ep_b.actions)
        np.testing.assert_array_equal(ep_a.observations["x"], ep_b.observations["x"])


def test_interrupted_collection_leaves_nothing_behind(tmp_path: Path) -> None:
    root = tmp_path / "datasets"
    with pytest.raises(KeyboardInterrupt):
        collect_dataset(Parity, lambda env, seed: Noise(env, seed, fail_on=2), 4, "ns/cut-v0",
                        root=root, progress=False)  # fmt: skip
    assert not (root / "ns" / "cut-v0").exists()
    assert list(tmp_path.iterdir()) in ([], [root])


def test_failure_while_writing_leaves_no_partial_dataset(tmp_path: Path, monkeypatch) -> None:
    def write_half_then_fail(dataset_id, buffers, **kwargs):
        (collect_module.get_dataset_path(dataset_id) / "data").mkdir(parents=True)
        raise OSError("disk full")

    monkeypatch.setattr(collect_module.minari, "create_dataset_from_buffers", write_half_then_fail)
    root = tmp_path / "datasets"
    with pytest.raises(OSError, match="disk full"):
        collect_dataset(Parity, Noise, 2, "ns/half-v0", root=root, progress=False)
    assert not (root / "ns" / "half-v0").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["datasets"]  # scratch folder removed


def test_existing_dataset_is_kept_unless_overwrite(tmp_path: Path) -> None:
    collect_dataset(Parity, Noise, 2, "same-v0", root=tmp_path, progress=False)

    def never(env, seed):
        raise AssertionError("collection must not start")

    with pytest.raises(FileExistsError, match="same-v0"):
        collect_dataset(Parity, never, 2, "same-v0", root=tmp_path, progress=False)
    again = collect_dataset(Parity, Noise, 4, "same-v0", root=tmp_path, overwrite=True,
                            progress=False)  # fmt: skip
    assert again.dataset.total_episodes == 2 and again.kept_seeds == [0, 2]


def test_bad_arguments_raise_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="3 episodes, 2 seeds"):
        collect_dataset(Parity, Noise, 3, "x-v0", seeds=[0, 1], root=tmp_path)
    with pytest.raises(ValueError, match="positive int"):
        collect_dataset(Parity, Noise, 0, "x-v0", root=tmp_path)
    with pytest.raises(KeyError, match=r"\['coverage'\] missing from the reset info"):
        collect_dataset(Parity, Noise, 1, "x-v0", info_keys=["coverage"], root=tmp_path,
                        progress=False)  # fmt: skip


def test_cli_collects_pusht(tmp_path: Path, capsys) -> None:
    status = main(["collect", "--task", "pusht", "--episodes", "2", "--obs", "keypoints",
                   "--out", str(tmp_path), "--no-progress"])  # fmt: skip
    assert status == 0
    assert "kept 2 of 2 episodes" in capsys.readouterr().out
    dataset = minari.load_dataset(str(tmp_path / "cot_gym" / "pusht-keypoints-v0"))
    assert dataset.total_episodes == 2 and dataset.observation_space.shape == (20,)
    # --jobs runs the episodes in processes (the task's bound methods pickle): same demos.
    assert main(["collect", "--task", "pusht", "--episodes", "2", "--obs", "keypoints",
                 "--out", str(tmp_path / "jobs"), "--jobs", "2", "--no-progress"]) == 0  # fmt: skip
    in_jobs = minari.load_dataset(str(tmp_path / "jobs" / "cot_gym" / "pusht-keypoints-v0"))
    for a, b in zip(dataset.iterate_episodes(), in_jobs.iterate_episodes(), strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)


@pytest.mark.parametrize("argv", [["--help"], ["collect", "--help"]])
def test_cli_help(argv: list[str], capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 0 and "usage: cot-gym" in capsys.readouterr().out


def test_cli_reports_bad_obs_mode(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match=r"observation modes .* got 'rgb'"):
        main(["collect", "--task", "pusht", "--episodes", "1", "--obs", "rgb",
              "--out", str(tmp_path)])  # fmt: skip


def test_a_relative_datasets_folder_works(tmp_path, monkeypatch):
    """`cot-gym quickstart` passes `quickstart/datasets`: Minari must get an absolute path."""
    monkeypatch.chdir(tmp_path)
    result = collect_dataset(
        lambda: gym.make("cot_gym/PushT-v0"), PushTExpert, 1, "cot_gym/rel-test-v0",
        seeds=[0], root="relative/datasets", progress=False,
    )  # fmt: skip
    assert result.path.is_absolute()
    assert (tmp_path / "relative" / "datasets" / "cot_gym" / "rel-test-v0").is_dir()
    assert result.dataset.total_episodes == 1


def test_collecting_in_processes_gives_the_same_dataset(tmp_path):
    from cot_gym.train import _as_dataset, ensure_dataset

    def collect(jobs: int) -> Path:
        root = tmp_path / str(jobs)
        dataset_id = "cot_gym/pusht-jobs-v0"
        return ensure_dataset("pusht", "keypoints", dataset_id, 4, root, progress=False, jobs=jobs)

    folders = [collect(1), collect(2)]
    one, two = (_as_dataset(folder) for folder in folders)
    assert one.total_episodes == two.total_episodes == 4
    for a, b in zip(one.iterate_episodes(), two.iterate_episodes(), strict=True):
        assert a.id == b.id
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.actions, b.actions)
    assert one.storage.metadata["algorithm_name"] == two.storage.metadata["algorithm_name"]

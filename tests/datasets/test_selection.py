"""Selecting what to learn from: episode subsets and splits, and state entries by name."""

import json
from pathlib import Path

import numpy as np
import pytest
from ecosystem_files import episodes, write_dp_pusht_zarr, write_lerobot_v3, write_robomimic

from agents.datasets import open_dataset
from agents.datasets.selection import parse_ids, val_mask

LENGTHS = [4, 5, 6, 7]


def actions(source) -> list[np.ndarray]:
    return [episode["actions"] for episode in source.iter_episodes()]


@pytest.fixture
def lerobot(tmp_path: Path) -> tuple[Path, list[dict[str, np.ndarray]]]:
    eps = episodes(LENGTHS)
    return write_lerobot_v3(tmp_path / "ds", eps, codec=None, episodes_per_file=4), eps


def test_episode_ids_and_ranges_parse() -> None:
    assert parse_ids("0:3,7") == [0, 1, 2, 7]
    assert parse_ids([5, 1]) == [5, 1]
    for bad, message in [("0:x", "not an id or a start:stop range"), ("3:3", "is empty")]:
        with pytest.raises(ValueError, match=message):
            parse_ids(bad)


def test_lerobot_episodes_are_read_by_their_episode_index(lerobot) -> None:
    folder, eps = lerobot
    source = open_dataset(folder, episodes=[3, 1])
    assert source.episode_ids == [1, 3] and source.info["episodes"] == 2
    assert source.total_steps() == LENGTHS[1] + LENGTHS[3]  # from the index, in reading order
    for got, want in zip(actions(source), [eps[1], eps[3]], strict=True):
        np.testing.assert_array_equal(got, want["action"])
    with pytest.raises(KeyError, match=r"has no episode 9; its ids run 0..3"):
        open_dataset(folder, episodes="2,9")


def test_lerobot_splits_come_from_info_json(lerobot) -> None:
    folder, eps = lerobot
    info_file = folder / "meta/info.json"
    info = json.loads(info_file.read_text())
    info_file.write_text(json.dumps(info | {"splits": {"train": "0:3", "test": "3:4"}}))
    source = open_dataset(folder, split="test")
    np.testing.assert_array_equal(actions(source)[0], eps[3]["action"])
    assert len(open_dataset(folder, split="train", episodes="1:4")) == 2  # both apply
    with pytest.raises(KeyError, match=r"names no split 'val'; its splits are \['test', 'train'\]"):
        open_dataset(folder, split="val")


def test_robomimic_masks_are_its_splits(tmp_path: Path) -> None:
    eps = episodes(LENGTHS)
    path = write_robomimic(tmp_path / "d.hdf5", eps, masks={"train": [0, 2, 3], "valid": [1]})
    source = open_dataset(path, split="valid")
    assert source.episode_ids == [1]
    np.testing.assert_array_equal(actions(source)[0], eps[1]["action"])
    assert len(open_dataset(path, split="train", episodes=[0, 1, 2])) == 2


def test_val_ratio_holds_out_episodes_as_diffusion_policy_does(tmp_path: Path) -> None:
    eps = episodes([3 + i for i in range(10)])
    path = write_dp_pusht_zarr(tmp_path / "p.zarr", eps)
    train = open_dataset(path, obs_keys=["state"], split="train", val_ratio=0.2)
    val = open_dataset(path, obs_keys=["state"], split="val", val_ratio=0.2)
    # Diffusion Policy's get_val_mask(10, 0.2, seed=42): 2 episodes, drawn by default_rng(42).
    held = np.flatnonzero(val_mask(10, 0.2, seed=42))
    assert held.tolist() == sorted(np.random.default_rng(42).choice(10, 2, replace=False))
    assert val.episode_ids == held.tolist()
    assert sorted(train.episode_ids + val.episode_ids) == list(range(10))
    assert val_mask(3, 0.9).sum() == 2 and val_mask(3, 0.01).sum() == 1  # one kept each side
    with pytest.raises(ValueError, match="choose split 'train' or 'val' of it"):
        open_dataset(path, obs_keys=["state"], val_ratio=0.2)
    reopened = open_dataset(path, **train.options)  # as a resumed run reopens it
    assert reopened.episode_ids == train.episode_ids


def test_state_entries_are_chosen_by_their_names(lerobot) -> None:
    folder, eps = lerobot  # observation.state names its entries motor_0, motor_1
    source = open_dataset(folder, obs_keys=["observation.state[motor_1,motor_0]=swapped"])
    assert source.obs_shapes == {"swapped": (2,)}
    assert source.info["obs_keys"] == ["observation.state[motor_1,motor_0]=swapped"]
    first = next(source.iter_episodes())["observations"]["swapped"]
    np.testing.assert_array_equal(first, eps[0]["state"][:, [1, 0]])
    with pytest.raises(KeyError, match=r"has no entries \['elbow'\]; its names are "
                                       r"\['motor_0', 'motor_1'\]"):  # fmt: skip
        open_dataset(folder, obs_keys=["observation.state[elbow]"])


def test_entry_names_need_a_dataset_that_names_them(tmp_path: Path) -> None:
    path = write_dp_pusht_zarr(tmp_path / "p.zarr", episodes([4], state_dim=5))
    source = open_dataset(path, obs_keys=["state[0,3]=picked"])  # positions work anywhere
    assert source.obs_shapes == {"picked": (2,)}
    with pytest.raises(KeyError, match="the dataset names no entries of 'state'"):
        open_dataset(path, obs_keys=["state[x]"])


def test_cot_gym_train_reads_the_selected_episodes(tmp_path: Path) -> None:
    from agents import CotAgent
    from cot_gym.cli import main

    path = write_dp_pusht_zarr(tmp_path / "p.zarr", episodes([18] * 6, state_dim=5))
    out = tmp_path / "run"
    assert main(["train", "--task", "pusht", "--obs", "keypoints", "--dataset", str(path),
                 "--dataset-episodes", "0:4", "--split", "train", "--val-ratio", "0.25",
                 "--steps", "2", "--batch-size", "4", "--num-workers", "0", "--n-clusters", "2",
                 "--eval-episodes", "0", "--checkpoint-every", "0", "--no-progress",
                 "--out", str(out)]) == 0  # fmt: skip
    info = CotAgent.load(out / "model.zip", device="cpu").dataset_info
    assert info["episodes"] == 3  # 4 chosen, 1 held out
    assert info["selection"] == "episodes='0:4', split='train', val_ratio=0.25, val_seed=42"
    options = json.loads((out / "train.json").read_text())["dataset_options"]
    assert options["episodes"] == "0:4" and options["val_ratio"] == 0.25


def test_selection_options_need_a_dataset_of_those_formats(tmp_path: Path, capsys) -> None:
    from cot_gym.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--task", "pusht", "--obs", "keypoints", "--dataset", "cot_gym/none-v0",
              "--split", "train", "--out", str(tmp_path / "run")])  # fmt: skip
    assert exit_info.value.code == 2
    message = capsys.readouterr().err
    assert "--split, --val-ratio and --frame-store apply to a LeRobot, robomimic or zarr" in message

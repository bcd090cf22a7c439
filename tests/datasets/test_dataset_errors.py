"""Every bad input the readers meet is an error naming the problem (or a counted warning)."""

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from ecosystem_files import episodes, write_dp_pusht_zarr, write_lerobot_v3, write_robomimic

from agents.data import Demonstrations
from agents.datasets import open_dataset, parse_key_spec


def test_a_missing_key_lists_the_keys_the_dataset_has(tmp_path: Path) -> None:
    folder = write_lerobot_v3(tmp_path / "ds", episodes([4, 4]), codec="h264")
    with pytest.raises(
        KeyError,
        match=r"no key 'observation.wrist'.*its keys: "
        r"observation.image \[16, 16, 3\] video, observation.state \[2\] float32",
    ):
        open_dataset(folder, obs_keys=["observation.wrist=pixels"])  # fmt: skip
    with pytest.raises(KeyError, match="no key 'actions'"):
        open_dataset(folder, action_key="actions")


@pytest.mark.parametrize(
    ("spec", "message"),
    [("state[a:b]", "not an index or slice"), ("a+b", "name the result"),
     ("img=", "nothing after '='"), ("x[1:2:3:4]", "not an index or slice")],
)  # fmt: skip
def test_malformed_key_specs_say_what_is_expected(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_key_spec(spec)


def test_an_action_dim_unlike_the_envs_is_refused(tmp_path: Path) -> None:
    from agents import CotAgent

    path = write_dp_pusht_zarr(tmp_path / "p.zarr", episodes([8, 8], act_dim=3))
    agent = CotAgent("MlpPolicy", horizon=4, n_obs_steps=1, n_action_steps=2, verbose=0,
                     action_space=gym.spaces.Box(0, 512, (2,)), num_workers=0)  # fmt: skip
    with pytest.raises(ValueError, match=r"actions have dim 3, the agent expects 2 \(its action"):
        agent.learn(open_dataset(path, obs_keys=["state"]), n_steps=1, progress_bar=False)


def test_short_episodes_are_dropped_with_a_count(tmp_path: Path) -> None:
    path = write_dp_pusht_zarr(tmp_path / "p.zarr", episodes([3, 10, 2, 6]))
    source = open_dataset(path, obs_keys=["state"])
    with pytest.warns(UserWarning, match="dropped 2 of 4 episodes shorter than 4 steps"):
        demos = Demonstrations.from_dataset(source, min_length=4)
    assert demos.episode_ends.tolist() == [10, 16]
    with pytest.raises(ValueError, match="all 4 episodes are shorter than 11 steps"):
        Demonstrations.from_dataset(source, min_length=11)


def test_mixed_image_sizes_name_both_episodes(tmp_path: Path) -> None:
    eps = episodes([4, 4]) + episodes([5], size=12)
    path = write_robomimic(tmp_path / "d.hdf5", eps)
    with pytest.raises(
        ValueError,
        match=r"mixed image sizes in 'agentview_image': demo_2 is "
        r"12x12x3, demo_0 is 16x16x3",
    ):
        list(open_dataset(path).iter_episodes())  # fmt: skip


def test_an_unreadable_video_names_its_codec_and_decoder(tmp_path: Path) -> None:
    folder = write_lerobot_v3(tmp_path / "ds", episodes([4, 4]), codec="av1")
    video = folder / "videos/observation.image/chunk-000/file-000.mp4"
    video.write_bytes(b"\x00" * 64 + video.read_bytes()[64:200])
    with pytest.raises(
        ValueError,
        match=r"file-000.mp4: cannot decode this av1 video.*"
        r"'libdav1d' decoder",
    ):
        list(open_dataset(folder).iter_episodes())  # fmt: skip


def test_nans_name_the_episode_and_row(tmp_path: Path) -> None:
    eps = episodes([5, 6], state_dim=5)
    eps[1]["state"][3, 1] = np.nan
    path = write_dp_pusht_zarr(tmp_path / "p.zarr", eps, zarr_format=3)
    source = open_dataset(path, obs_keys=["state[:2]=agent_pos"])
    with pytest.raises(ValueError, match=r"episode 1: 'agent_pos' must be finite.*at row 3"):
        list(source.iter_episodes())


def test_unknown_layouts_and_paths(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="in no layout this library reads: expected a LeRobot"):
        open_dataset(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        open_dataset(tmp_path / "nowhere")
    path = write_dp_pusht_zarr(tmp_path / "p.zarr", episodes([4]))
    with pytest.raises(ValueError, match="only robomimic files have mask/<filter> lists"):
        open_dataset(path, filter_key="train")


def test_a_missing_optional_package_names_the_extra(tmp_path: Path, monkeypatch) -> None:
    folder = write_lerobot_v3(tmp_path / "ds", episodes([4]), codec="h264")
    source = open_dataset(folder)
    monkeypatch.setitem(sys.modules, "av", None)  # as if PyAV were not installed
    with pytest.raises(ImportError, match=r"pip install cot-gym\[datasets\]"):
        list(source.iter_episodes())

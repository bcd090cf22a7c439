"""Each reader on files laid out as its ecosystem writes them (see ecosystem_files.py)."""

from pathlib import Path

import numpy as np
import pytest
from ecosystem_files import (
    ENV_ARGS,
    episodes,
    write_dp_pusht_zarr,
    write_lerobot_v3,
    write_lerobot_v21,
    write_robomimic,
)

from agents.datasets import detect_format, open_dataset

LENGTHS = [5, 7, 6]


def assert_same_frames(decoded: np.ndarray, source: np.ndarray) -> None:
    """Lossy video: every frame is its own (means 8 levels apart) and close to it."""
    assert decoded.shape == source.shape and decoded.dtype == np.uint8
    means = np.abs(decoded.mean((1, 2, 3)) - source.mean((1, 2, 3)))
    assert means.max() < 3, means
    assert np.abs(decoded.astype(int) - source).mean() < 4


@pytest.mark.parametrize(
    ("version", "codec"), [("v3.0", "av1"), ("v3.0", "h264"), ("v2.1", "av1"), ("v2.1", "h264")]
)
def test_lerobot_video_episodes_come_back_in_order(tmp_path: Path, version, codec) -> None:
    eps = episodes(LENGTHS)
    writer = write_lerobot_v3 if version == "v3.0" else write_lerobot_v21
    folder = writer(tmp_path / "ds", eps, fps=10, codec=codec)
    assert detect_format(folder) == "lerobot"
    source = open_dataset(folder)
    assert source.info["format"] == f"lerobot-{version}" and source.info["fps"] == 10.0
    assert source.obs_shapes == {"image": (16, 16, 3), "state": (2,)}
    got = list(source.iter_episodes())
    assert [len(e["actions"]) for e in got] == LENGTHS
    for episode, expected in zip(got, eps, strict=True):
        np.testing.assert_array_equal(episode["actions"], expected["action"])
        np.testing.assert_array_equal(episode["observations"]["state"], expected["state"])
        assert_same_frames(episode["observations"]["image"], expected["image"])


def test_lerobot_png_images_and_camera_names(tmp_path: Path) -> None:
    eps = episodes(LENGTHS)
    folder = write_lerobot_v3(tmp_path / "ds", eps, codec=None, image_key="observation.images.top")
    source = open_dataset(folder)
    assert source.info["obs_keys"] == ["observation.images.top=images/top",
                                       "observation.state=state"]  # fmt: skip
    for episode, expected in zip(source.iter_episodes(), eps, strict=True):
        np.testing.assert_array_equal(episode["observations"]["images/top"], expected["image"])


def test_lerobot_keys_renamed_and_sliced(tmp_path: Path) -> None:
    eps = episodes(LENGTHS, state_dim=5)
    folder = write_lerobot_v3(tmp_path / "ds", eps, codec="h264")
    source = open_dataset(
        folder, obs_keys=["observation.image=pixels", "observation.state[:2]=agent_pos"],
        action_key="action[1]",
    )  # fmt: skip
    assert source.obs_shapes == {"pixels": (16, 16, 3), "agent_pos": (2,)}
    first = next(source.iter_episodes())
    np.testing.assert_array_equal(first["observations"]["agent_pos"], eps[0]["state"][:, :2])
    np.testing.assert_array_equal(first["actions"], eps[0]["action"][:, 1:2])


def test_robomimic_filters_and_env_args(tmp_path: Path) -> None:
    eps = episodes(LENGTHS)
    path = write_robomimic(tmp_path / "demo.hdf5", eps, masks={"train": [0, 2], "valid": [1]})
    assert detect_format(path) == "robomimic"
    source = open_dataset(path, filter_key="train")
    assert source.reader.episode_names == ["demo_0", "demo_2"]
    assert source.info["metadata"]["env_args"] == ENV_ARGS
    assert source.info["metadata"]["filters"] == ["train", "valid"]
    assert source.info["fps"] == 20.0  # robosuite's control_freq
    got = list(source.iter_episodes())
    np.testing.assert_array_equal(got[1]["observations"]["agentview_image"], eps[2]["image"])
    np.testing.assert_allclose(got[1]["observations"]["robot0_eef_pos"], eps[2]["state"])
    np.testing.assert_allclose(got[1]["actions"], eps[2]["action"])
    with pytest.raises(KeyError, match=r"no mask/test; its filters are \['train', 'valid'\]"):
        open_dataset(path, filter_key="test")


@pytest.mark.parametrize(("zarr_format", "name"), [(2, "pusht.zarr"), (3, "pusht.zarr"),
                                                   (2, "pusht.zarr.zip")])  # fmt: skip
def test_diffusion_policy_pusht_zarr(tmp_path: Path, zarr_format: int, name: str) -> None:
    eps = episodes(LENGTHS, state_dim=5)
    path = write_dp_pusht_zarr(tmp_path / name, eps, zarr_format)
    assert detect_format(path) == "zarr"
    source = open_dataset(path, obs_keys=["img=pixels", "state[:2]=agent_pos"])
    assert source.info["format"] == f"zarr-replay-v{zarr_format}"
    got = list(source.iter_episodes())
    assert [len(e["actions"]) for e in got] == LENGTHS
    # DP stores img as float32 0..255: it comes back as the exact uint8 pixels.
    np.testing.assert_array_equal(got[2]["observations"]["pixels"], eps[2]["image"])
    np.testing.assert_array_equal(got[2]["observations"]["agent_pos"], eps[2]["state"][:, :2])
    # Diffusion Policy's low-dim push-T input: 9 keypoints then the agent position (20-D).
    lowdim = open_dataset(path, obs_keys=["keypoint+state[:2]=obs"])
    assert lowdim.obs_shapes == {"obs": (20,)}
    obs = next(lowdim.iter_episodes())["observations"]["obs"]
    np.testing.assert_array_equal(obs[:, 18:], eps[0]["state"][:, :2])


def test_learn_reads_a_folder_and_records_its_fps(tmp_path: Path) -> None:
    from agents import CotAgent

    eps = episodes([12, 14], state_dim=2)
    folder = write_lerobot_v3(tmp_path / "ds", eps, codec=None)
    source = open_dataset(folder, obs_keys=["observation.state=state"])
    agent = CotAgent("MlpPolicy", horizon=4, n_obs_steps=2, n_action_steps=2, batch_size=8,
                     n_clusters=2, num_workers=0, seed=0, verbose=0)  # fmt: skip
    agent.learn(source, n_steps=2, progress_bar=False)
    assert agent.dataset_info["fps"] == 10.0
    assert agent.dataset_info["obs_keys"] == ["observation.state=state"]
    agent.save(tmp_path / "model.zip")
    loaded = CotAgent.load(tmp_path / "model.zip", device="cpu")
    assert loaded.dataset_info == agent.dataset_info


def test_a_path_alone_is_recognised_with_the_formats_defaults(tmp_path: Path) -> None:
    from agents.data import Demonstrations

    path = write_dp_pusht_zarr(tmp_path / "pusht.zarr", episodes(LENGTHS, state_dim=5), 3)
    demos = Demonstrations.from_dataset(str(path))
    assert demos.info["format"] == "zarr-replay-v3"
    assert sorted(demos.observations) == ["img", "keypoint", "n_contacts", "state"]
    assert demos.image_keys == ["img"] and demos.episode_ends.tolist() == [5, 12, 18]


def test_demonstrations_from_a_reader_equal_those_from_its_episodes(tmp_path: Path) -> None:
    from agents.data import Demonstrations

    path = write_robomimic(tmp_path / "d.hdf5", episodes([3, 9, 6, 8]))
    source = open_dataset(path)
    assert source.total_steps(min_length=4) == 23  # the index's count, nothing decoded
    with pytest.warns(UserWarning, match="dropped 1 of 4"):
        direct = Demonstrations.from_dataset(source, min_length=4)  # into arrays sized once
    listed = Demonstrations.from_dataset(
        [e for e in source.iter_episodes() if len(e["actions"]) >= 4]
    )
    assert direct.episode_ends.tolist() == listed.episode_ends.tolist() == [9, 15, 23]
    for key, value in listed.observations.items():
        np.testing.assert_array_equal(direct.observations[key], value)


def test_an_episode_index_that_undercounts_is_an_error(tmp_path: Path, monkeypatch) -> None:
    from agents.data import Demonstrations

    # The readers check lengths against their files (tests/datasets/test_dataset_errors.py);
    # this is the backstop for a reader whose index still undercounts.
    path = write_dp_pusht_zarr(tmp_path / "p.zarr", episodes([5, 6]))
    source = open_dataset(path, obs_keys=["state"])
    monkeypatch.setattr(source, "total_steps", lambda min_length=1: 4)
    with pytest.raises(ValueError, match="episode index counts 4 steps, its episodes hold more"):
        Demonstrations.from_dataset(source)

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


# ---------------------------------------------------------------- malformed files, each named
def _edit_parquet(file: Path, edit) -> None:
    """Rewrite ``file`` with ``edit(table) -> table`` (pyarrow)."""
    import pyarrow.parquet as pq

    pq.write_table(edit(pq.read_table(file)), file)


def _lerobot(tmp_path: Path, lengths: list[int] | None = None) -> Path:
    """A v3.0 folder: its episodes share data/chunk-000/file-000.parquet and one h264 mp4."""
    lengths = lengths or [4, 6]
    return write_lerobot_v3(tmp_path / "ds", episodes(lengths), codec="h264",
                            episodes_per_file=len(lengths))  # fmt: skip


def _every_other_row_of_episode_1(table):
    import pyarrow.compute as pc

    odd = pc.equal(pc.bit_wise_and(table["frame_index"], 1), 1)
    return table.filter(pc.invert(pc.and_(pc.equal(table["episode_index"], 1), odd)))


def _set_column(name: str, change):
    """An edit setting column ``name`` to ``change(values)`` (numpy)."""

    def edit(table):
        values = change(table[name].to_numpy().copy())
        return table.set_column(table.schema.get_field_index(name), name, [values])

    return edit


@pytest.mark.parametrize(
    ("edit", "message"),
    [(_every_other_row_of_episode_1,
      r"data/chunk-000/file-000.parquet: episode 1 has 3 rows, its length in "
      r".*meta/episodes/chunk-000/file-000.parquet is 6; frame_index 1, 3, 5 missing"),
     (_set_column("frame_index", lambda f: np.where(f == 2, 1, f)),
      r"episode 0 has 4 rows, its length .* is 4; frame_index 2 missing; 1 rows repeat"),
     (_set_column("index", lambda i: i + 1),
      r"file-000.parquet: episode 0's rows have index 1 .. 4, .* says dataset_from_index 0 .. "
      r"dataset_to_index 4"),
     (_set_column("timestamp", lambda t: t + np.float32(0.4)),
      r"file-000.parquet: episode 0's timestamps run 0.4000 .. 0.7000 s, outside its 4 frames "
      r"at 10 fps \(0 .. 0.3000 s\)")],
    ids=["rows-missing", "frame-repeated", "index-shifted", "timestamps-shifted"],
)  # fmt: skip
def test_frame_rows_unlike_the_episode_index_are_refused(tmp_path: Path, edit, message) -> None:
    from agents.datasets.errors import DatasetFormatError

    folder = _lerobot(tmp_path)
    _edit_parquet(folder / "data/chunk-000/file-000.parquet", edit)
    source = open_dataset(folder)
    with pytest.raises(DatasetFormatError, match=message):
        list(source.iter_episodes())


def test_a_length_unlike_the_index_range_is_refused(tmp_path: Path) -> None:
    from agents.datasets.errors import DatasetFormatError

    folder = _lerobot(tmp_path)
    index = folder / "meta/episodes/chunk-000/file-000.parquet"
    _edit_parquet(index, _set_column("length", lambda n: n // 2))
    with pytest.raises(
        DatasetFormatError,
        match=r"meta/episodes/chunk-000/file-000.parquet: episode 0 has length 2 but "
        r"dataset_from_index 0 .. dataset_to_index 4 \(4 rows\)",
    ):
        open_dataset(folder)  # fmt: skip


_VIDEO = "videos/observation.image"


@pytest.mark.parametrize(
    ("shift", "message"),
    # Episodes of 4 and 6 frames at 10 fps share one 10-frame video: 0 .. 0.4 and 0.4 .. 1.0 s.
    [({"from": (0, 0.4)},
      r"file-000.parquet: episode 0's observation.image video runs from_timestamp 0.4000 .. "
      r"to_timestamp 0.4000 s \(0.0000 s\), but its 4 frames at 10 fps take 0.4000 s"),
     ({"to": (1, 1.2)}, r"episode 1's observation.image video runs from_timestamp 0.4000 .. "
      r"to_timestamp 1.2000 s \(0.8000 s\), but its 6 frames at 10 fps take 0.6000 s"),
     ({"from": (0, 0.4), "to": (0, 0.8)},
      r"episode 1's observation.image video starts at from_timestamp 0.4000 s, inside episode "
      r"0's span \(to 0.8000 s\) of videos/observation.image chunk 0 file 0"),
     ({"from": (1, 0.6), "to": (1, 1.2)},
      r"file-000.mp4: frames asked for at t=0.6000 .. 1.1000 s, but the video's 10 frames end "
      r"at 1.0000 s.*episode 1's observation.image from from_timestamp 0.6000 s")],
    ids=["from-off-by-an-episode", "to-too-late", "span-in-the-next-episode", "past-the-video"],
)  # fmt: skip
def test_video_spans_unlike_the_episode_or_the_video_are_refused(
    tmp_path: Path, shift: dict[str, tuple[int, float]], message: str
) -> None:
    from agents.datasets.errors import DatasetFormatError

    folder = _lerobot(tmp_path)
    index = folder / "meta/episodes/chunk-000/file-000.parquet"
    for bound, (episode, value) in shift.items():
        column = f"{_VIDEO}/{bound}_timestamp"
        _edit_parquet(index, _set_column(column, lambda t, e=episode, v=value: _put(t, e, v)))
    with pytest.raises(DatasetFormatError, match=message):
        list(open_dataset(folder).iter_episodes())


def _put(values: np.ndarray, at: int, value: float) -> np.ndarray:
    values[at] = value
    return values


def _info(folder: Path) -> dict:
    import json

    return json.loads((folder / "meta/info.json").read_text())


def test_a_corrupt_info_json_names_the_file_and_line(tmp_path: Path) -> None:
    from agents.datasets.errors import DatasetFormatError

    folder = _lerobot(tmp_path)
    file = folder / "meta/info.json"
    lines = file.read_text().splitlines()
    line = next(i for i, text in enumerate(lines, 1) if '"fps"' in text)
    lines[line - 1] = lines[line - 1].replace(",", ",,")
    file.write_text("\n".join(lines))
    with pytest.raises(
        DatasetFormatError, match=rf"meta/info.json: not valid JSON at line {line} column"
    ):
        open_dataset(folder)


@pytest.mark.parametrize("field", ["data_path", "fps", "features", "codebase_version"])
def test_info_json_without_a_field_names_it(tmp_path: Path, field: str) -> None:
    import json

    from agents.datasets.errors import DatasetFormatError

    folder = _lerobot(tmp_path)
    info = _info(folder)
    del info[field]
    (folder / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        DatasetFormatError, match=rf"meta/info.json: missing the field\(s\) \['{field}'\]"
    ):
        open_dataset(folder)


def test_video_features_without_a_video_path_are_refused(tmp_path: Path) -> None:
    import json

    from agents.datasets.errors import DatasetFormatError

    folder = _lerobot(tmp_path)
    info = _info(folder) | {"video_path": None}
    (folder / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        DatasetFormatError,
        match=r"info.json: features \['observation.image'\] are videos but 'video_path' is None",
    ):
        open_dataset(folder)


@pytest.mark.parametrize(
    ("name", "when"),
    [("data/chunk-000/file-000.parquet", "reading"),
     ("meta/episodes/chunk-000/file-000.parquet", "opening")],
)  # fmt: skip
def test_a_truncated_parquet_names_the_file(tmp_path: Path, name: str, when: str) -> None:
    from agents.datasets.errors import DatasetFormatError

    folder = _lerobot(tmp_path)
    file = folder / name
    file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])
    with pytest.raises(
        DatasetFormatError, match=rf"{name}: not a readable parquet file \(ArrowInvalid.*truncated"
    ):
        list(open_dataset(folder).iter_episodes())  # opening fails first for the index


def test_a_truncated_robomimic_file_names_it(tmp_path: Path) -> None:
    from agents.data import Demonstrations
    from agents.datasets.errors import DatasetFormatError

    path = write_robomimic(tmp_path / "lift.hdf5", episodes([5, 5]))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(
        DatasetFormatError,
        match=r"lift.hdf5: h5py cannot read this HDF5 file \(.*truncated.*\); the file may be",
    ):
        Demonstrations.from_dataset(str(path))  # as learn("lift.hdf5") reads it


def test_an_hdf5_file_without_demos_says_what_robomimic_has(tmp_path: Path) -> None:
    import h5py

    from agents.datasets.errors import DatasetFormatError

    with h5py.File(tmp_path / "other.hdf5", "w") as file:
        file.create_dataset("observations", data=np.zeros((3, 2)))
    with pytest.raises(
        DatasetFormatError,
        match=r"other.hdf5: not a robomimic HDF5 file: no data/demo_<i> groups "
        r"\(it holds \['observations'\]\)",
    ):
        open_dataset(tmp_path / "other.hdf5")  # fmt: skip


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_a_zarr_store_without_arrays_is_named_as_one(tmp_path: Path, zarr_format: int) -> None:
    import zarr

    from agents.data import Demonstrations
    from agents.datasets.errors import DatasetFormatError

    zarr.open_group(str(tmp_path / "empty.zarr"), mode="w", zarr_format=zarr_format)
    with pytest.raises(
        DatasetFormatError,
        match=r"empty.zarr: a zarr store without the data/<key> arrays and meta/episode_ends "
        r"Diffusion Policy's ReplayBuffer writes \(it holds nothing\)",
    ):
        Demonstrations.from_dataset(str(tmp_path / "empty.zarr"))  # once "not ... Minari"
    (tmp_path / "bare.zarr").mkdir()
    with pytest.raises(DatasetFormatError, match=r"bare.zarr: a folder without zarr group"):
        open_dataset(tmp_path / "bare.zarr")


def test_jpeg2k_image_caches_are_read_with_imagecodecs(tmp_path: Path) -> None:
    pytest.importorskip("imagecodecs")
    eps = episodes([4, 5])
    path = write_dp_pusht_zarr(tmp_path / "cache.zarr.zip", eps, jpeg2k=True)
    read = list(open_dataset(path, obs_keys=["img=pixels", "state"]).iter_episodes())
    for episode, stored in zip(read, eps, strict=True):
        pixels = episode["observations"]["pixels"]
        assert pixels.dtype == np.uint8 and pixels.shape == stored["image"].shape
        # Jpeg2k(level=50) is lossy: within a few levels of the frames written.
        assert np.abs(pixels.astype(int) - stored["image"]).max() <= 4


def test_jpeg2k_without_imagecodecs_names_the_codec_and_the_install(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest
) -> None:
    pytest.importorskip("imagecodecs")
    from numcodecs.registry import codec_registry

    from agents.datasets import zarr_replay
    from agents.datasets.errors import DatasetFormatError

    path = write_dp_pusht_zarr(tmp_path / "cache.zarr.zip", episodes([4]), jpeg2k=True)
    # As in an environment without imagecodecs: its codecs unregistered, its import failing.
    monkeypatch.delitem(codec_registry, "imagecodecs_jpeg2k", raising=False)
    monkeypatch.setitem(sys.modules, "imagecodecs.numcodecs", None)
    zarr_replay._register_image_codecs.cache_clear()
    request.addfinalizer(zarr_replay._register_image_codecs.cache_clear)
    with pytest.raises(
        DatasetFormatError,
        match=r"cache.zarr.zip: its arrays are compressed with the 'imagecodecs_jpeg2k' codec; "
        r"numcodecs does not provide it; .*`pip install imagecodecs`",
    ):
        open_dataset(path)


def test_a_column_unlike_its_info_json_shape_names_the_file_and_key(tmp_path: Path) -> None:
    import json

    from agents.datasets.errors import DatasetFormatError

    folder = _lerobot(tmp_path)
    info = _info(folder)
    info["features"]["observation.state"]["shape"] = [3]  # the parquet holds 2 per row
    (folder / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        DatasetFormatError,
        match=r"file-000.parquet: episode 0's 'observation.state' column holds 8 values for 4 "
        r"rows of shape \(3,\) \(info.json\)",
    ):
        list(open_dataset(folder).iter_episodes())  # fmt: skip

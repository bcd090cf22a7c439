"""Exports open as LeRobot 0.6.1 opens them: the frame parquet through Hugging Face ``datasets``
with the Features LeRobot derives from ``info.json``, tasks as LeRobot's pandas index, the
per-episode statistics columns, files split by size; and our reader reads all of it back."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from datasets.exceptions import DatasetGenerationError
from ecosystem_files import episodes, write_lerobot_v3
from lerobot_features import load_frames

from agents.datasets import open_dataset
from agents.datasets.lerobot_stats import image_stats
from agents.datasets.lerobot_writer import write_lerobot

LENGTHS = [5, 7, 6, 4]
TASK = "Push the T-shaped block onto the T."
KEYS = ["observation.image=pixels", "observation.agent_pos=agent_pos",
        "observation.gripper=gripper"]  # fmt: skip


def demos(lengths: list[int] = LENGTHS, size: int = 16) -> list[dict]:
    """Episodes with an image, a 2-D and a width-1 observation, rewards and terminations."""
    out = []
    for i, e in enumerate(episodes(lengths, size=size)):
        n = len(e["action"])
        obs = {"pixels": e["image"], "agent_pos": e["state"], "gripper": e["state"][:, :1] / 512}
        rewards, ends = np.linspace(0, 1, n) + i, np.arange(n) == n - 1
        out.append({"observations": obs, "actions": e["action"], "rewards": rewards,
                    "terminations": ends})  # fmt: skip
    return out


def concat(eps: list[dict], key: str) -> np.ndarray:
    return np.concatenate([e["observations"][key] if key in e["observations"] else e[key]
                           for e in eps])  # fmt: skip


def episode_table(folder: Path) -> pa.Table:
    return pq.read_table(folder / "meta/episodes/chunk-000/file-000.parquet")


@pytest.mark.parametrize("codec", [None, "h264"])
def test_exports_load_with_the_features_lerobot_derives(tmp_path: Path, codec) -> None:
    eps = demos()
    folder = write_lerobot(eps, tmp_path / "ds", fps=10, task=TASK, video_codec=codec)
    features = json.loads((folder / "meta/info.json").read_text())["features"]
    for key in ("next.reward", "next.done", "observation.gripper", "timestamp", "index"):
        assert features[key]["shape"] == [1], key
    frames = load_frames(folder, tmp_path / "hf")  # raises where a column does not cast
    assert len(frames) == sum(LENGTHS)
    first = frames[0]
    assert isinstance(first["next.reward"], float) and isinstance(first["next.done"], bool)
    assert isinstance(first["observation.gripper"], float) and len(first["action"]) == 2
    rows = frames.with_format("numpy")
    np.testing.assert_array_equal(rows["action"], concat(eps, "actions"))
    np.testing.assert_array_equal(rows["observation.agent_pos"], concat(eps, "agent_pos"))
    np.testing.assert_array_equal(rows["observation.gripper"], concat(eps, "gripper")[:, 0])
    np.testing.assert_allclose(rows["next.reward"], concat(eps, "rewards"), rtol=1e-6)
    np.testing.assert_array_equal(rows["next.done"], concat(eps, "terminations"))
    np.testing.assert_array_equal(rows["index"], np.arange(sum(LENGTHS)))
    if codec is None:  # PNG frames, decoded by datasets.Image
        pixels = np.stack([np.asarray(im) for im in frames["observation.image"]])
        np.testing.assert_array_equal(pixels, concat(eps, "pixels"))
    else:
        assert "observation.image" not in frames.column_names  # in the mp4 files


def test_the_features_check_fails_on_one_element_lists(tmp_path: Path) -> None:
    # The layout earlier exports had (what LeRobot could not open): shape [1], a list column.
    folder = write_lerobot(demos(), tmp_path / "ds", fps=10, video_codec=None)
    file = folder / "data/chunk-000/file-000.parquet"
    table = pq.read_table(file)
    rewards = table["next.reward"].combine_chunks()
    listed = pa.FixedSizeListArray.from_arrays(rewards, 1)
    table = table.set_column(table.schema.get_field_index("next.reward"), "next.reward", listed)
    pq.write_table(table, file)
    with pytest.raises(DatasetGenerationError) as error:
        load_frames(folder, tmp_path / "hf")
    assert "Couldn't cast" in str(error.value.__cause__)


def test_real_lerobot_layouts_pass_the_features_check(tmp_path: Path) -> None:
    for codec in (None, "h264"):
        folder = write_lerobot_v3(tmp_path / f"ds-{codec}", episodes(LENGTHS), codec=codec)
        assert len(load_frames(folder, tmp_path / "hf")) == sum(LENGTHS)


def test_tasks_are_the_pandas_index_lerobot_reads(tmp_path: Path) -> None:
    folder = write_lerobot(demos(), tmp_path / "ds", fps=10, task=TASK, video_codec=None)
    tasks = pd.read_parquet(folder / "meta/tasks.parquet")  # LeRobot's load_tasks
    assert tasks.index.name == "task" and list(tasks.columns) == ["task_index"]
    assert tasks.iloc[0].name == TASK  # what ds[i]["task"] is
    assert int(tasks.loc[TASK].task_index) == 0  # get_task_index
    assert episode_table(folder)["tasks"].to_pylist() == [[TASK]] * len(LENGTHS)


def test_episode_stats_columns_and_stats_json(tmp_path: Path) -> None:
    eps = demos()
    folder = write_lerobot(eps, tmp_path / "ds", fps=10, video_codec="h264")
    rows = episode_table(folder).to_pylist()
    for row, episode in zip(rows, eps, strict=True):
        n = len(episode["actions"])
        np.testing.assert_allclose(row["stats/action/mean"], episode["actions"].mean(0), rtol=1e-6)
        np.testing.assert_allclose(row["stats/action/std"], episode["actions"].std(0), rtol=1e-5)
        np.testing.assert_allclose(row["stats/action/q50"], np.median(episode["actions"], 0))
        assert row["stats/action/count"] == [n]
        assert np.shape(row["stats/next.reward/max"]) == (1,)
        assert row["stats/next.reward/max"] == [pytest.approx(episode["rewards"].max())]
        assert row["stats/timestamp/max"] == [pytest.approx((n - 1) / 10)]
        pixels = episode["observations"]["pixels"]
        median = np.quantile(pixels, 0.5, (0, 1, 2), method="inverted_cdf")  # a pixel level
        for stat, ours in [("mean", pixels.mean((0, 1, 2))), ("min", pixels.min((0, 1, 2))),
                           ("max", pixels.max((0, 1, 2))), ("std", pixels.std((0, 1, 2))),
                           ("q50", median)]:  # fmt: skip
            got = np.asarray(row[f"stats/observation.image/{stat}"])
            assert got.shape == (3, 1, 1), stat  # LeRobot's per-channel shape
            np.testing.assert_allclose(got[:, 0, 0], ours / 255, atol=1e-6, err_msg=stat)
        assert row["stats/observation.image/count"] == [n]
    stats = json.loads((folder / "meta/stats.json").read_text())
    actions = concat(eps, "actions")
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], actions.std(0), rtol=1e-5)
    np.testing.assert_allclose(stats["action"]["min"], actions.min(0))
    assert stats["action"]["count"] == [sum(LENGTHS)]
    pixels = concat(eps, "pixels")
    np.testing.assert_allclose(np.asarray(stats["observation.image"]["std"])[:, 0, 0],
                               pixels.std((0, 1, 2)) / 255, atol=1e-6)  # fmt: skip


def test_camera_stats_count_a_sample_of_long_episodes() -> None:
    # As LeRobot: ~T ** 0.75 frames of a long episode, strided to ~150 px from 300 px up.
    levels = (np.arange(2000) % 256).astype(np.uint8)  # frame k is all level k mod 256
    frames = np.broadcast_to(levels[:, None, None, None], (2000, 320, 320, 3))
    stats = image_stats(frames)
    assert stats["count"].tolist() == [int(2000**0.75)]  # 299 frames
    assert stats["min"].ravel().tolist() == [0.0] * 3  # the first frame is always in
    np.testing.assert_allclose(stats["mean"].ravel(), levels.mean() / 255, atol=0.01)
    assert image_stats(frames[:80])["count"].tolist() == [80]  # every frame of a short one


def test_data_files_split_by_size_into_chunks(tmp_path: Path) -> None:
    eps = demos([5, 7, 6, 4, 6, 5])
    folder = write_lerobot(eps, tmp_path / "ds", fps=10, video_codec=None,
                           data_files_size_in_mb=0.003, chunks_size=2)  # fmt: skip
    info = json.loads((folder / "meta/info.json").read_text())
    assert info["data_files_size_in_mb"] == 0.003 and info["chunks_size"] == 2
    table = episode_table(folder)
    places = list(zip(table["data/chunk_index"].to_pylist(), table["data/file_index"].to_pylist(),
                      strict=True))  # fmt: skip
    distinct = sorted(set(places))
    assert len(distinct) >= 3, places  # ~1.8 KB of parquet per episode
    assert places == sorted(places)  # episodes fill one file after another
    expected = [(i // 2, i % 2) for i in range(len(distinct))]  # file-001, then chunk-001
    assert distinct == expected
    spans = zip(table["dataset_from_index"].to_pylist(), table["dataset_to_index"].to_pylist(),
                strict=True)  # fmt: skip
    for (chunk, file), (start, stop) in zip(places, spans, strict=True):
        index = pq.read_table(folder / f"data/chunk-{chunk:03d}/file-{file:03d}.parquet")["index"]
        assert set(range(start, stop)) <= set(index.to_pylist())  # whole episodes per file
    assert len(load_frames(folder, tmp_path / "hf")) == sum(len(e["actions"]) for e in eps)
    source = open_dataset(folder, obs_keys=KEYS)
    for got, episode in zip(source.iter_episodes(), eps, strict=True):
        np.testing.assert_array_equal(got["actions"], episode["actions"])
        for key in ("pixels", "agent_pos", "gripper"):
            np.testing.assert_array_equal(got["observations"][key], episode["observations"][key])


def test_video_files_split_by_size(tmp_path: Path) -> None:
    eps = demos([12, 10, 11], size=32)
    folder = write_lerobot(eps, tmp_path / "ds", fps=10, video_codec="h264",
                           video_files_size_in_mb=0.002)  # fmt: skip
    rows = episode_table(folder).to_pylist()
    prefix = "videos/observation.image"
    files = [row[f"{prefix}/file_index"] for row in rows]
    assert len(set(files)) >= 2 and files == sorted(files), files
    assert all(row["data/file_index"] == 0 for row in rows)  # the parquet is far from full
    for k, row in enumerate(rows):
        first_in_file = k == 0 or files[k - 1] != files[k]
        start = 0.0 if first_in_file else rows[k - 1][f"{prefix}/to_timestamp"]
        assert row[f"{prefix}/from_timestamp"] == pytest.approx(start)
        span = row[f"{prefix}/to_timestamp"] - row[f"{prefix}/from_timestamp"]
        assert span == pytest.approx(row["length"] / 10)
        assert (folder / f"videos/observation.image/chunk-000/file-{files[k]:03d}.mp4").is_file()
    source = open_dataset(folder, obs_keys=KEYS)
    for got, episode in zip(source.iter_episodes(), eps, strict=True):
        frames, expected = got["observations"]["pixels"], episode["observations"]["pixels"]
        assert np.abs(frames.astype(int) - expected).mean() < 4  # each its own frame, H.264-close


def test_earlier_exports_with_one_element_lists_still_read(tmp_path: Path) -> None:
    eps = [{**e, "actions": e["actions"][:, :1]} for e in demos()]
    folder = write_lerobot(eps, tmp_path / "ds", fps=10, video_codec=None)
    file = folder / "data/chunk-000/file-000.parquet"
    table = pq.read_table(file)  # rewrite `action` as the old exports stored it
    listed = pa.FixedSizeListArray.from_arrays(table["action"].combine_chunks(), 1)
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", listed), file)
    got = list(open_dataset(folder, obs_keys=KEYS).iter_episodes())
    np.testing.assert_array_equal(np.concatenate([g["actions"] for g in got]),
                                  concat(eps, "actions"))  # fmt: skip


def test_bad_input_is_refused_and_leaves_no_folder(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="video_files_size_in_mb must be positive, got 0"):
        write_lerobot(demos(), tmp_path / "ds", fps=10, video_files_size_in_mb=0)
    eps = demos()
    del eps[2]["rewards"]
    with pytest.raises(ValueError, match="episode 2 has no rewards, episode 0 has"):
        write_lerobot(eps, tmp_path / "ds", fps=10, video_codec="h264")
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nor its temporary folder

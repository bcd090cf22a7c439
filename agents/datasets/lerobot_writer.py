"""Write episodes as a LeRobot v3.0 dataset folder (the layout `agents.datasets.lerobot` reads
and LeRobot 0.6.1's ``LeRobotDataset`` opens).

- ``data/chunk-XXX/file-YYY.parquet``: one row per frame, one row group per episode. A feature
  of shape ``[1]`` (``next.reward``, ``timestamp``, a width-1 action) is a plain scalar column,
  a wider one a fixed-size list, an image (``video_codec=None``) a struct of PNG ``bytes`` and
  ``path`` (LeRobot's ``image`` dtype): the columns Hugging Face ``datasets`` casts to the
  ``Features`` LeRobot derives from ``info.json``.
- ``videos/<key>/chunk-XXX/file-YYY.mp4`` per image key (AV1 by default, as LeRobot), the
  episodes one after the other.
- A file takes episodes until the next would bring it to ``data_files_size_in_mb`` /
  ``video_files_size_in_mb`` (its size so far plus the episode's at the file's bytes per
  frame, LeRobot's rule); then the next file index, and after ``chunks_size`` files the next
  chunk. The first episode of a file always fits.
- ``meta/episodes/chunk-000/file-000.parquet``: one row per episode: ``length``, ``tasks``,
  ``dataset_from_index`` / ``dataset_to_index``, ``data/chunk_index`` / ``data/file_index``,
  per video key ``videos/<key>/chunk_index``, ``file_index``, ``from_timestamp`` and
  ``to_timestamp`` (seconds inside its mp4), and ``stats/<feature>/<stat>`` of every feature
  (`agents.datasets.lerobot_stats`).
- ``meta/tasks.parquet``: LeRobot's pandas frame of tasks: the task strings are its index
  (named ``task``), ``task_index`` its column. ``meta/stats.json``: the dataset's statistics.
  ``meta/info.json``: counts, ``fps``, the path templates, file sizes and ``features``.

Memory: one episode's frames and columns at a time on their way to the files, and per
episode its index row (with its statistics).
"""

from __future__ import annotations

import io
import json
import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from agents.common.observations import flatten_obs, is_image
from agents.datasets.lerobot_stats import Stats, aggregate_stats, array_stats, image_stats
from agents.datasets.optional import require
from agents.datasets.video import VideoWriter

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
#: LeRobot 0.6.1's defaults: files per chunk folder, and the sizes at which a file is full.
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
_MB = 1024**2
#: The encoder's keyframe interval and quality, LeRobot's (recorded in ``info.json``).
_GOP, _CRF = 2, 30

#: pandas' schema metadata of a frame whose index (the task strings, named ``task``) is stored
#: as the column ``task``: what ``DataFrame.to_parquet`` writes, so ``pandas.read_parquet``
#: (LeRobot's ``load_tasks``) gives the tasks back as the index.
_TASKS_PANDAS_METADATA = {
    "index_columns": ["task"],
    "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                        "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
    "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
         "numpy_type": "int64", "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode",
         "numpy_type": "object", "metadata": None},
    ],
    "attributes": {},
    "creator": {"library": "cot-gym"},
    "pandas_version": "2.0.0",
}  # fmt: skip


def lerobot_names(shapes: Mapping[str, tuple[int, ...]], dtypes: Mapping[str, Any]) -> dict:
    """Our observation keys -> LeRobot feature names, as the Hub's datasets name them.

    One image key is ``observation.image`` (several: ``observation.images.<key>``); one
    low-dim key is ``observation.state`` (several: ``observation.<key>``); ``/`` -> ``.``.
    """
    images = [k for k in shapes if is_image(shapes[k], dtypes[k])]
    lowdim = [k for k in shapes if k not in images]
    names = {}
    for key in images:
        name = "observation.image" if len(images) == 1 else f"observation.images.{key}"
        names[key] = name.replace("/", ".")
    for key in lowdim:
        name = "observation.state" if len(lowdim) == 1 else f"observation.{key}"
        names[key] = name.replace("/", ".")
    return names


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


class _FileIndex:
    """The chunk and file index of the file being written, and when to move to the next."""

    def __init__(self, limit_mb: float, chunks_size: int) -> None:
        self.limit, self.chunks_size = limit_mb * _MB, chunks_size
        self.chunk = self.file = 0

    def is_full(self, size: float, frames: int, more: int) -> bool:
        """Whether ``more`` frames would bring a file of ``size`` bytes and ``frames`` frames
        to the limit (at its bytes per frame so far); never for an empty file."""
        return frames > 0 and size + size / frames * more >= self.limit

    def advance(self) -> None:
        self.file += 1
        if self.file == self.chunks_size:
            self.chunk, self.file = self.chunk + 1, 0

    @property
    def fields(self) -> dict[str, int]:
        return {"chunk_index": self.chunk, "file_index": self.file}


class _FrameFiles:
    """The frame parquet files: episodes appended as row groups, a new file when one is full."""

    def __init__(self, root: Path, schema: Any, limit_mb: float, chunks_size: int) -> None:
        self.root, self.schema = root, schema
        self.index = _FileIndex(limit_mb, chunks_size)
        self.writer: Any = None
        self.path: Path | None = None
        self.frames = 0

    def write(self, table: Any) -> dict[str, int]:
        """Append one episode's ``table``; its file's ``chunk_index`` and ``file_index``."""
        pq = require("pyarrow.parquet")
        if self.writer is not None and self.index.is_full(
            os.path.getsize(self.path), self.frames, table.num_rows
        ):
            self.close()
            self.index.advance()
        if self.writer is None:
            self.path = self.root / DATA_PATH.format(**self.index.fields)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer, self.frames = pq.ParquetWriter(self.path, self.schema), 0
        self.writer.write_table(table)
        self.frames += table.num_rows
        return self.index.fields

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class _VideoFiles:
    """One image key's mp4 files: episodes one after the other, a new file when one is full."""

    def __init__(self, root: Path, key: str, fps: int, codec: str, limit_mb: float,
                 chunks_size: int) -> None:  # fmt: skip
        self.root, self.key, self.fps, self.codec = root, key, fps, codec
        self.index = _FileIndex(limit_mb, chunks_size)
        self.video: VideoWriter | None = None

    def write(self, frames: np.ndarray) -> dict[str, Any]:
        """Append one episode's ``frames`` ``(T, H, W, 3)`` uint8; its index columns."""
        video = self.video
        if video is not None and self.index.is_full(video.size_estimate, video.frames, len(frames)):
            self.close()
            self.index.advance()
        if self.video is None:
            path = self.root / VIDEO_PATH.format(video_key=self.key, **self.index.fields)
            self.video = VideoWriter(path, self.fps, self.codec, gop=_GOP, crf=_CRF)
        start = self.video.frames / self.fps
        self.video.write(frames)
        prefix = f"videos/{self.key}"
        return {f"{prefix}/chunk_index": self.index.chunk, f"{prefix}/file_index": self.index.file,
                f"{prefix}/from_timestamp": start,
                f"{prefix}/to_timestamp": self.video.frames / self.fps}  # fmt: skip

    def close(self) -> None:
        if self.video is not None:
            self.video.close()
            self.video = None

    def abort(self) -> None:
        if self.video is not None:  # leaves no half-written file behind
            self.video.__exit__(RuntimeError, None, None)
            self.video = None


def _feature(dtype: np.dtype, width: int, name: str) -> dict[str, Any]:
    """``info.json``'s entry of a low-dim column: ``shape [1]`` is a scalar per frame."""
    names = None if width == 1 else [f"{name}_{i}" for i in range(width)]
    return {"dtype": str(np.dtype(dtype)), "shape": [width], "names": names}


class _FolderWriter:
    """Builds the folder in ``tmp`` episode by episode (see `write_lerobot`)."""

    def __init__(self, tmp: Path, fps: int, task: str, video_codec: str | None,
                 names: Mapping[str, str] | None, data_mb: float, video_mb: float,
                 chunks_size: int) -> None:  # fmt: skip
        self.tmp, self.fps, self.task, self.codec, self.names = tmp, fps, task, video_codec, names
        self.data_mb, self.video_mb, self.chunks_size = data_mb, video_mb, chunks_size
        self.features: dict[str, dict[str, Any]] = {}
        self.episodes: list[dict[str, Any]] = []
        self.stats: dict[str, list[Stats]] = {}
        self.shapes: dict[str, tuple[int, ...]] = {}
        self.keymap: dict[str, str] = {}
        self.images: list[str] = []
        self.videos: dict[str, _VideoFiles] = {}
        self.frame_files: _FrameFiles | None = None
        self.with_rewards = False
        self.frames = 0

    def _start(self, obs: Mapping[str, np.ndarray], action_dim: int, rewards: bool) -> None:
        """Fix the features from the first episode; open the frame and video files."""
        pa = require("pyarrow")
        self.shapes = {k: v.shape[1:] for k, v in obs.items()}
        dtypes = {k: v.dtype for k, v in obs.items()}
        self.keymap = dict(self.names or lerobot_names(self.shapes, dtypes))
        self.images = [k for k in obs if is_image(self.shapes[k], dtypes[k])]
        self.with_rewards = rewards
        for key in self.images:
            height, width, channels = self.shapes[key]
            entry: dict[str, Any] = {"dtype": "video" if self.codec else "image",
                                     "shape": [height, width, channels],
                                     "names": ["height", "width", "channels"]}  # fmt: skip
            if self.codec is not None:
                entry["info"] = {
                    "video.height": height, "video.width": width, "video.codec": self.codec,
                    "video.pix_fmt": "yuv420p", "video.fps": self.fps, "video.channels": channels,
                    "has_audio": False, "video.g": _GOP, "video.crf": _CRF, "is_depth_map": False,
                }  # fmt: skip
                self.videos[key] = _VideoFiles(self.tmp, self.keymap[key], self.fps, self.codec,
                                               self.video_mb, self.chunks_size)  # fmt: skip
            self.features[self.keymap[key]] = entry
        for key in obs:
            if key not in self.images:
                width = int(np.prod(self.shapes[key]))
                self.features[self.keymap[key]] = _feature(dtypes[key], width, self.keymap[key])
        self.features["action"] = _feature(np.float32, action_dim, "action")
        if rewards:
            self.features["next.reward"] = _feature(np.float32, 1, "next.reward")
            self.features["next.done"] = _feature(np.bool_, 1, "next.done")
        self.features["timestamp"] = _feature(np.float32, 1, "timestamp")
        for name in ("frame_index", "episode_index", "index", "task_index"):
            self.features[name] = _feature(np.int64, 1, name)
        self.frame_files = _FrameFiles(self.tmp, self._schema(pa), self.data_mb, self.chunks_size)

    def _schema(self, pa: Any) -> Any:
        """The frame parquet's columns (videos live in the mp4 files)."""
        fields = []
        for name, feature in self.features.items():
            if feature["dtype"] == "video":
                continue
            if feature["dtype"] == "image":
                kind = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
            else:
                kind = pa.from_numpy_dtype(np.dtype(feature["dtype"]))
                if feature["shape"] != [1]:
                    kind = pa.list_(kind, feature["shape"][0])
            fields.append(pa.field(name, kind))
        return pa.schema(fields)

    def add(self, episode: Mapping[str, Any]) -> None:
        pa = require("pyarrow")
        index = len(self.episodes)
        actions = np.asarray(episode["actions"], dtype=np.float32)
        actions = actions.reshape(len(actions), -1)
        steps = len(actions)
        obs = {k: np.asarray(v)[:steps] for k, v in flatten_obs(episode["observations"]).items()}
        rewards = episode.get("rewards")
        if index == 0:
            self._start(obs, actions.shape[1], rewards is not None)
        got = {k: v.shape[1:] for k, v in obs.items()}
        if got != self.shapes:
            raise ValueError(f"episode {index} has observations {got}, episode 0 {self.shapes}")
        if (rewards is not None) != self.with_rewards:
            which = ("has rewards, episode 0 has none" if rewards is not None
                     else "has no rewards, episode 0 has")  # fmt: skip
            raise ValueError(f"episode {index} {which}: give every episode rewards or none")
        columns: dict[str, np.ndarray] = {}
        spans: dict[str, Any] = {}
        for key, value in obs.items():
            if key in self.videos:
                spans |= self.videos[key].write(value)
            elif key in self.images:
                columns[self.keymap[key]] = value
            else:
                columns[self.keymap[key]] = value.reshape(steps, -1)
        columns["action"] = actions
        if self.with_rewards:
            columns["next.reward"] = np.asarray(rewards, np.float32)[:steps]
            done = np.zeros(steps, bool)
            done[-1] = bool(np.asarray(episode.get("terminations", [True]))[-1])
            columns["next.done"] = done
        columns |= {
            "timestamp": np.arange(steps, dtype=np.float32) / self.fps,
            "frame_index": np.arange(steps, dtype=np.int64),
            "episode_index": np.full(steps, index, np.int64),
            "index": np.arange(self.frames, self.frames + steps, dtype=np.int64),
            "task_index": np.zeros(steps, np.int64),
        }
        stats = {self.keymap[key]: image_stats(obs[key]) for key in self.images}
        stats |= {name: array_stats(v) for name, v in columns.items() if name not in stats}
        table = pa.table({name: self._arrow(name, value) for name, value in columns.items()},
                         schema=self.frame_files.schema)  # fmt: skip
        data = self.frame_files.write(table)
        row: dict[str, Any] = {
            "episode_index": index, "tasks": [self.task], "length": steps,
            "data/chunk_index": data["chunk_index"], "data/file_index": data["file_index"],
            "dataset_from_index": self.frames, "dataset_to_index": self.frames + steps, **spans,
        }  # fmt: skip
        for name, values in stats.items():
            self.stats.setdefault(name, []).append(values)
            row |= {f"stats/{name}/{k}": v.tolist() for k, v in values.items()}
        row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        self.episodes.append(row)
        self.frames += steps

    def _arrow(self, name: str, value: np.ndarray) -> Any:
        """One episode's column as the schema has it (PNG structs, scalars or lists)."""
        pa = require("pyarrow")
        kind = self.frame_files.schema.field(name).type
        if self.features[name]["dtype"] == "image":
            return pa.array([{"bytes": _png(image), "path": None} for image in value], kind)
        if pa.types.is_fixed_size_list(kind):
            flat = pa.array(np.ascontiguousarray(value).ravel(), kind.value_type)
            return pa.FixedSizeListArray.from_arrays(flat, kind.list_size)
        return pa.array(value.reshape(len(value)), kind)

    def finish(self, robot_type: str | None) -> None:
        """Close the files; write the episode index, tasks, stats and info."""
        pa, pq = require("pyarrow"), require("pyarrow.parquet")
        if not self.episodes:
            raise ValueError("no episodes to write")
        self.frame_files.close()
        for video in self.videos.values():
            video.close()
        meta = self.tmp / "meta"
        (self.tmp / EPISODES_PATH).parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), self.tmp / EPISODES_PATH)
        tasks = pa.table({"task_index": pa.array([0], pa.int64()), "task": [self.task]})
        tasks = tasks.replace_schema_metadata({"pandas": json.dumps(_TASKS_PANDAS_METADATA)})
        pq.write_table(tasks, meta / "tasks.parquet")
        stats = {name: {k: v.tolist() for k, v in aggregate_stats(s).items()}
                 for name, s in self.stats.items()}  # fmt: skip
        info = {
            "codebase_version": "v3.0", "robot_type": robot_type,
            "total_episodes": len(self.episodes), "total_frames": self.frames, "total_tasks": 1,
            "chunks_size": self.chunks_size, "data_files_size_in_mb": self.data_mb,
            "video_files_size_in_mb": self.video_mb, "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH if self.videos else None,
            "features": self.features,
        }  # fmt: skip
        (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
        (meta / "stats.json").write_text(json.dumps(stats, indent=4) + "\n")

    def abort(self) -> None:
        if self.frame_files is not None:
            self.frame_files.close()
        for video in self.videos.values():
            video.abort()
        shutil.rmtree(self.tmp, ignore_errors=True)


def write_lerobot(
    episodes: Iterable[Mapping[str, Any]],
    folder: str | Path,
    fps: int,
    task: str = "",
    video_codec: str | None = "av1",
    robot_type: str | None = None,
    names: Mapping[str, str] | None = None,
    overwrite: bool = False,
    data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
    video_files_size_in_mb: float = VIDEO_FILES_SIZE_IN_MB,
    chunks_size: int = CHUNKS_SIZE,
) -> Path:
    """Write ``episodes`` (``observations``: an array or dict of arrays with T or T+1 rows,
    ``actions`` (T, A), optional ``rewards`` and ``terminations`` (T,)) to ``folder``.

    A frame row holds the observation before its action, so a (T+1)-row observation loses
    its last row, as LeRobot records. The folder appears only when complete.

    Args:
        episodes: The episodes, read one at a time.
        folder: The dataset folder to create.
        fps: Frames per second (LeRobot's ``fps``; push-T: 10).
        task: The task description every episode gets (``meta/tasks.parquet``).
        video_codec: ``"av1"`` or ``"h264"`` mp4 video for image keys; None stores PNGs.
        robot_type: ``info.json``'s ``robot_type``.
        names: Our observation key -> LeRobot feature name (default: `lerobot_names`).
        overwrite: Replace an existing ``folder``.
        data_files_size_in_mb: Size (MiB) at which a frame parquet file is full.
        video_files_size_in_mb: Size (MiB) at which an mp4 file is full.
        chunks_size: Files per ``chunk-XXX`` folder.

    Raises:
        FileExistsError: If ``folder`` exists and not ``overwrite``.
        ValueError: On an empty dataset, episodes whose keys, shapes or rewards differ, or a
            size or ``chunks_size`` that is not positive.
    """
    sizes = {"data_files_size_in_mb": data_files_size_in_mb, "chunks_size": chunks_size,
             "video_files_size_in_mb": video_files_size_in_mb}  # fmt: skip
    for name, value in sizes.items():
        if not value > 0:
            raise ValueError(f"{name} must be positive, got {value}")
    folder = Path(folder)
    if folder.exists() and not overwrite:
        raise FileExistsError(f"{folder} exists; pass overwrite=True to replace it")
    tmp = folder.with_name(f".{folder.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    writer = _FolderWriter(tmp, fps, task, video_codec, names, data_files_size_in_mb,
                           video_files_size_in_mb, chunks_size)  # fmt: skip
    try:
        for episode in episodes:
            writer.add(episode)
        writer.finish(robot_type)
    except BaseException:
        writer.abort()
        raise
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder

"""Write episodes as a LeRobot v3.0 dataset folder (the layout `agents.datasets.lerobot` reads
and ``lerobot``'s own tools open).

One frame parquet (``data/chunk-000/file-000.parquet``), one episode index
(``meta/episodes/chunk-000/file-000.parquet``), ``meta/info.json``, ``meta/stats.json``,
``meta/tasks.parquet`` and, per image key, one mp4 holding every episode in turn
(``videos/<key>/chunk-000/file-000.mp4``; AV1 by default, as LeRobot) or, with
``video_codec=None``, lossless PNG frames inside the parquet (LeRobot's ``image`` dtype).

Memory: the low-dim columns of every episode (they go into one parquet at the end) and one
episode's frames at a time on their way to the encoder.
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
from agents.datasets.optional import require
from agents.datasets.video import VideoWriter

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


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


class _ImageStats:
    """Per-channel min / max / mean / std of frames in [0, 1], as LeRobot's ``stats.json``
    holds them for images (shape ``(C, 1, 1)``), accumulated episode by episode."""

    def __init__(self) -> None:
        self.count, self.sum, self.sumsq = 0, 0.0, 0.0
        self.min, self.max = np.inf, -np.inf

    def add(self, frames: np.ndarray) -> None:
        values = frames.reshape(-1, frames.shape[-1]).astype(np.float64) / 255.0
        self.count += len(values)
        self.sum = self.sum + values.sum(0)
        self.sumsq = self.sumsq + (values**2).sum(0)
        self.min, self.max = (
            np.minimum(self.min, values.min(0)),
            np.maximum(self.max, values.max(0)),
        )

    def as_dict(self) -> dict[str, list]:
        mean = self.sum / self.count
        std = np.sqrt(np.maximum(self.sumsq / self.count - mean**2, 0.0))

        def column(values: Any) -> list:
            return np.asarray(values).reshape(-1, 1, 1).tolist()

        return {"min": column(self.min), "max": column(self.max), "mean": column(mean),
                "std": column(std), "count": [self.count]}  # fmt: skip


def _stats(values: np.ndarray) -> dict[str, list]:
    values = values.astype(np.float64)
    return {"min": values.min(0).tolist(), "max": values.max(0).tolist(),
            "mean": values.mean(0).tolist(), "std": values.std(0).tolist(),
            "count": [len(values)]}  # fmt: skip


class _FolderWriter:
    """Builds the folder in ``tmp`` episode by episode (see `write_lerobot`)."""

    def __init__(self, tmp: Path, fps: int, task: str, video_codec: str | None,
                 names: Mapping[str, str] | None) -> None:  # fmt: skip
        self.tmp, self.fps, self.task, self.codec, self.names = tmp, fps, task, video_codec, names
        self.columns: dict[str, list[np.ndarray]] = {}
        self.episodes: list[dict[str, Any]] = []
        self.videos: dict[str, VideoWriter] = {}
        self.image_stats: dict[str, _ImageStats] = {}
        self.shapes: dict[str, tuple[int, ...]] = {}
        self.keymap: dict[str, str] = {}
        self.frames = 0

    def _start(self, obs: Mapping[str, np.ndarray]) -> None:
        """Fix the keys and shapes from the first episode; open one video per image key."""
        self.shapes = {k: v.shape[1:] for k, v in obs.items()}
        dtypes = {k: v.dtype for k, v in obs.items()}
        self.keymap = dict(self.names or lerobot_names(self.shapes, dtypes))
        images = [k for k in obs if is_image(self.shapes[k], dtypes[k])]
        self.image_stats = {k: _ImageStats() for k in images}
        if self.codec is not None:
            for key in images:
                path = VIDEO_PATH.format(video_key=self.keymap[key], chunk_index=0, file_index=0)
                self.videos[key] = VideoWriter(self.tmp / path, self.fps, self.codec)

    def _append(self, name: str, value: np.ndarray) -> None:
        self.columns.setdefault(name, []).append(value)

    def add(self, episode: Mapping[str, Any]) -> None:
        index = len(self.episodes)
        actions = np.asarray(episode["actions"], dtype=np.float32)
        actions = actions.reshape(len(actions), -1)
        steps = len(actions)
        obs = {k: np.asarray(v)[:steps] for k, v in flatten_obs(episode["observations"]).items()}
        if index == 0:
            self._start(obs)
        got = {k: v.shape[1:] for k, v in obs.items()}
        if got != self.shapes:
            raise ValueError(f"episode {index} has observations {got}, episode 0 {self.shapes}")
        row: dict[str, Any] = {
            "episode_index": index, "tasks": [self.task], "length": steps,
            "data/chunk_index": 0, "data/file_index": 0,
            "dataset_from_index": self.frames, "dataset_to_index": self.frames + steps,
        }  # fmt: skip
        for key, value in obs.items():
            name = self.keymap[key]
            if key in self.videos:
                video = self.videos[key]
                start = video.frames / self.fps
                video.write(value)
                row |= {f"videos/{name}/chunk_index": 0, f"videos/{name}/file_index": 0,
                        f"videos/{name}/from_timestamp": start,
                        f"videos/{name}/to_timestamp": video.frames / self.fps}  # fmt: skip
            elif key in self.image_stats:
                self._append(name, np.array([{"bytes": _png(im), "path": None} for im in value]))
            else:
                self._append(name, value.reshape(steps, -1))
            if key in self.image_stats:
                self.image_stats[key].add(value)
        self._append("action", actions)
        if episode.get("rewards") is not None:
            self._append("next.reward", np.asarray(episode["rewards"], np.float32)[:steps, None])
            done = np.zeros((steps, 1), bool)
            done[-1] = bool(np.asarray(episode.get("terminations", [True]))[-1])
            self._append("next.done", done)
        self._append("timestamp", np.arange(steps, dtype=np.float32) / self.fps)
        self._append("frame_index", np.arange(steps, dtype=np.int64))
        self._append("episode_index", np.full(steps, index, np.int64))
        self._append("index", np.arange(self.frames, self.frames + steps, dtype=np.int64))
        self._append("task_index", np.zeros(steps, np.int64))
        row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        self.episodes.append(row)
        self.frames += steps

    def finish(self, robot_type: str | None) -> None:
        """Close the videos; write the frame parquet, episode index, tasks, stats and info."""
        pa, pq = require("pyarrow"), require("pyarrow.parquet")
        if not self.episodes:
            raise ValueError("no episodes to write")
        for video in self.videos.values():
            video.close()
        table, stats = {}, {}
        for name, parts in self.columns.items():
            value = np.concatenate(parts)
            if value.dtype == object:  # PNG frames: LeRobot's image struct
                struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
                table[name] = pa.array(list(value), struct)
                continue
            stats[name] = _stats(value)
            if value.ndim == 2:
                table[name] = pa.FixedSizeListArray.from_arrays(pa.array(value.ravel()),
                                                                value.shape[1])  # fmt: skip
            else:
                table[name] = pa.array(value)
        stats |= {self.keymap[k]: s.as_dict() for k, s in self.image_stats.items()}
        data_file = self.tmp / DATA_PATH.format(chunk_index=0, file_index=0)
        data_file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(table), data_file)
        meta = self.tmp / "meta"
        (meta / "episodes/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes),
                       meta / "episodes/chunk-000/file-000.parquet")  # fmt: skip
        pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()), "task": [self.task]}),
                       meta / "tasks.parquet")  # fmt: skip
        info = {
            "codebase_version": "v3.0", "robot_type": robot_type,
            "total_episodes": len(self.episodes), "total_frames": self.frames, "total_tasks": 1,
            "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
            "fps": self.fps, "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH if self.videos else None,
            "features": self._features(),
        }  # fmt: skip
        (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
        (meta / "stats.json").write_text(json.dumps(stats, indent=4) + "\n")

    def abort(self) -> None:
        for video in self.videos.values():
            video.__exit__(RuntimeError, None, None)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def _features(self) -> dict[str, Any]:
        """``info.json``'s ``features``: dtype, shape, names (and video info) of each column."""
        features: dict[str, Any] = {}
        for key in self.image_stats:
            height, width, channels = self.shapes[key]
            entry: dict[str, Any] = {
                "dtype": "video" if key in self.videos else "image",
                "shape": [height, width, channels],
                "names": ["height", "width", "channels"],
            }
            if key in self.videos:
                entry["info"] = {
                    "video.height": height, "video.width": width, "video.codec": self.codec,
                    "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                    "video.fps": self.fps, "video.channels": channels, "has_audio": False,
                }  # fmt: skip
            features[self.keymap[key]] = entry
        for name, parts in self.columns.items():
            if name in features:
                continue
            width = parts[0].shape[1] if parts[0].ndim == 2 else 1
            features[name] = {
                "dtype": str(parts[0].dtype),
                "shape": [width],
                "names": [f"{name}_{i}" for i in range(width)] if parts[0].ndim == 2 else None,
            }
        return features


def write_lerobot(
    episodes: Iterable[Mapping[str, Any]],
    folder: str | Path,
    fps: int,
    task: str = "",
    video_codec: str | None = "av1",
    robot_type: str | None = None,
    names: Mapping[str, str] | None = None,
    overwrite: bool = False,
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

    Raises:
        FileExistsError: If ``folder`` exists and not ``overwrite``.
        ValueError: On an empty dataset or episodes whose keys or shapes differ.
    """
    folder = Path(folder)
    if folder.exists() and not overwrite:
        raise FileExistsError(f"{folder} exists; pass overwrite=True to replace it")
    tmp = folder.with_name(f".{folder.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    writer = _FolderWriter(tmp, fps, task, video_codec, names)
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

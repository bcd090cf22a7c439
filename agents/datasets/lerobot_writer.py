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
        names[key] = (
            "observation.image" if len(images) == 1 else f"observation.images.{key}"
        ).replace("/", ".")
    for key in lowdim:
        names[key] = ("observation.state" if len(lowdim) == 1 else f"observation.{key}").replace(
            "/", "."
        )
    return names


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def _stats(values: np.ndarray) -> dict[str, list]:
    return {
        "min": values.min(0).tolist(),
        "max": values.max(0).tolist(),
        "mean": values.mean(0).tolist(),
        "std": values.std(0).tolist(),
        "count": [len(values)],
    }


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
    pa = require("pyarrow")
    pq = require("pyarrow.parquet")
    folder = Path(folder)
    if folder.exists() and not overwrite:
        raise FileExistsError(f"{folder} exists; pass overwrite=True to replace it")
    tmp = folder.with_name(f".{folder.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    columns: dict[str, list[np.ndarray]] = {}
    episode_rows: list[dict[str, Any]] = []
    videos: dict[str, VideoWriter] = {}
    shapes: dict[str, tuple[int, ...]] = {}
    keymap: dict[str, str] = {}
    image_keys: list[str] = []
    total = 0
    try:
        for index, episode in enumerate(episodes):
            actions = np.asarray(episode["actions"], dtype=np.float32).reshape(
                len(episode["actions"]), -1
            )
            steps = len(actions)
            obs = {
                k: np.asarray(v)[:steps] for k, v in flatten_obs(episode["observations"]).items()
            }
            if index == 0:
                shapes = {k: v.shape[1:] for k, v in obs.items()}
                keymap = dict(names or lerobot_names(shapes, {k: v.dtype for k, v in obs.items()}))
                image_keys = [k for k, v in obs.items() if is_image(v.shape[1:], v.dtype)]
                if video_codec is not None:
                    videos = {
                        k: VideoWriter(
                            tmp
                            / VIDEO_PATH.format(video_key=keymap[k], chunk_index=0, file_index=0),
                            fps,
                            video_codec,
                        )
                        for k in image_keys
                    }
            got = {k: v.shape[1:] for k, v in obs.items()}
            if got != shapes:
                raise ValueError(f"episode {index} has observations {got}, episode 0 {shapes}")
            row: dict[str, Any] = {
                "episode_index": index,
                "tasks": [task],
                "length": steps,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": total,
                "dataset_to_index": total + steps,
            }
            for key, value in obs.items():
                if key in videos:
                    start = videos[key].frames / fps
                    videos[key].write(value)
                    prefix = f"videos/{keymap[key]}"
                    row |= {
                        f"{prefix}/chunk_index": 0,
                        f"{prefix}/file_index": 0,
                        f"{prefix}/from_timestamp": start,
                        f"{prefix}/to_timestamp": videos[key].frames / fps,
                    }
                elif key in image_keys:
                    columns.setdefault(keymap[key], []).append(
                        np.array([{"bytes": _png(im), "path": None} for im in value], object)
                    )
                else:
                    columns.setdefault(keymap[key], []).append(value.reshape(steps, -1))
            columns.setdefault("action", []).append(actions)
            rewards = episode.get("rewards")
            if rewards is not None:
                columns.setdefault("next.reward", []).append(
                    np.asarray(rewards, np.float32)[:steps, None]
                )
                done = np.zeros((steps, 1), bool)
                done[-1] = bool(np.asarray(episode.get("terminations", [True]))[-1])
                columns.setdefault("next.done", []).append(done)
            columns.setdefault("timestamp", []).append(np.arange(steps, dtype=np.float32) / fps)
            columns.setdefault("frame_index", []).append(np.arange(steps, dtype=np.int64))
            columns.setdefault("episode_index", []).append(np.full(steps, index, np.int64))
            columns.setdefault("index", []).append(np.arange(total, total + steps, dtype=np.int64))
            columns.setdefault("task_index", []).append(np.zeros(steps, np.int64))
            episode_rows.append(row)
            total += steps
        if not episode_rows:
            raise ValueError("no episodes to write")
        for writer in videos.values():
            writer.close()
        features = _features(columns, shapes, keymap, image_keys, videos, fps, video_codec)
        table = {}
        for name, parts in columns.items():
            value = np.concatenate(parts)
            if value.dtype == object:
                table[name] = pa.array(
                    list(value), pa.struct([("bytes", pa.binary()), ("path", pa.string())])
                )
            elif value.ndim == 2:
                table[name] = pa.FixedSizeListArray.from_arrays(
                    pa.array(value.ravel()), value.shape[1]
                )
            else:
                table[name] = pa.array(value)
        data_file = tmp / DATA_PATH.format(chunk_index=0, file_index=0)
        data_file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(table), data_file)
        for row in episode_rows:
            row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        meta = tmp / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(
            pa.Table.from_pylist(episode_rows), meta / "episodes/chunk-000/file-000.parquet"
        )
        pq.write_table(
            pa.table({"task_index": pa.array([0], pa.int64()), "task": [task]}),
            meta / "tasks.parquet",
        )
        stats = {
            name: _stats(np.concatenate(columns[name]).astype(np.float64))
            for name in columns
            if np.concatenate(columns[name][:1]).dtype != object
        }
        info = {
            "codebase_version": "v3.0",
            "robot_type": robot_type,
            "total_episodes": len(episode_rows),
            "total_frames": total,
            "total_tasks": 1,
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": fps,
            "splits": {"train": f"0:{len(episode_rows)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if videos else None,
            "features": features,
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
        (meta / "stats.json").write_text(json.dumps(stats, indent=4) + "\n")
    except BaseException:
        for writer in videos.values():
            writer.__exit__(RuntimeError, None, None)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder


def _features(
    columns: Mapping[str, list[np.ndarray]],
    shapes: Mapping[str, tuple[int, ...]],
    keymap: Mapping[str, str],
    image_keys: list[str],
    videos: Mapping[str, VideoWriter],
    fps: int,
    codec: str | None,
) -> dict[str, Any]:
    """``info.json``'s ``features``: dtype, shape, names (and video info) of every column."""
    features: dict[str, Any] = {}
    for key in image_keys:
        height, width, channels = shapes[key]
        entry: dict[str, Any] = {
            "dtype": "video" if key in videos else "image",
            "shape": [height, width, channels],
            "names": ["height", "width", "channels"],
        }
        if key in videos:
            entry["info"] = {
                "video.height": height,
                "video.width": width,
                "video.codec": codec,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": channels,
                "has_audio": False,
            }
        features[keymap[key]] = entry
    for name, parts in columns.items():
        if name in features or parts[0].dtype == object:
            continue
        width = parts[0].shape[1] if parts[0].ndim == 2 else 1
        features[name] = {
            "dtype": str(parts[0].dtype),
            "shape": [width],
            "names": [f"{name}_{i}" for i in range(width)] if parts[0].ndim == 2 else None,
        }
    return features

"""LeRobot dataset folders (v3.0 and v2.x), read directly: no ``lerobot`` package needed.

Layout (what ``lerobot``'s ``LeRobotDataset`` writes; ``lerobot`` itself pins an older
torch than this project installs, so the files are read here with pyarrow and PyAV):

- ``meta/info.json``: ``codebase_version``, ``fps``, ``features`` (dtype, shape, names and,
  for videos, ``info["video.codec"]``), ``data_path`` / ``video_path`` templates.
- v3.0: ``meta/episodes/chunk-*/file-*.parquet``, one row per episode: ``length``, the
  ``data/chunk_index`` / ``data/file_index`` of its frames and, per video key,
  ``videos/<key>/chunk_index``, ``file_index`` and ``from_timestamp`` (its start inside a
  file that several episodes share).
- v2.x: ``meta/episodes.jsonl`` (``episode_index``, ``length``); one parquet and one mp4 per
  episode, in chunk folders of ``chunks_size`` episodes.
- Frames: one parquet row per step (the observation before the action, ``action``,
  ``timestamp`` within the episode, ``frame_index``, ``episode_index``, ...); video
  features live in the mp4 files, image features as PNG bytes in the parquet.

Memory: the low-dim columns of one parquet file (the one the current episode is in) and the
decoded frames of one episode.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from agents.datasets.optional import require
from agents.datasets.reader import Feature, FormatReader
from agents.datasets.video import decode_frames

INFO_FILE = Path("meta") / "info.json"
#: The versions whose layout this reader knows.
VERSIONS = ("v2.0", "v2.1", "v3.0")
#: Bookkeeping columns of every frame table: never observations.
_INDEX_COLUMNS = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def is_lerobot(path: Path) -> bool:
    """Whether ``path`` is a LeRobot dataset folder (it has ``meta/info.json``)."""
    return (path / INFO_FILE).is_file()


def _obs_name(key: str) -> str:
    """``observation.images.top`` -> ``images/top`` (our nested-key separator)."""
    return key.removeprefix("observation.").replace(".", "/")


def _column_array(column: Any, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """A pyarrow column of (nested) fixed-length lists -> ``(T, *shape)`` numpy array."""
    pa = require("pyarrow")
    values = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    rows = len(values)
    while (
        pa.types.is_list(values.type)
        or pa.types.is_fixed_size_list(values.type)
        or (pa.types.is_large_list(values.type))
    ):
        values = values.flatten()
    array = values.to_numpy(zero_copy_only=False)
    if array.size != rows * int(np.prod(shape)):
        raise ValueError(
            f"a column holds {array.size} values for {rows} rows of shape {shape}: "
            "rows of unequal length"
        )
    return array.reshape(rows, *shape).astype(dtype, copy=False)


def _png_frames(column: Any) -> np.ndarray:
    """An image column (structs of PNG ``bytes`` and ``path``) -> ``(T, H, W, C)`` uint8."""
    from PIL import Image

    frames = []
    for item in column.to_pylist():
        data = item["bytes"] if isinstance(item, dict) else item
        frames.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
    return np.stack(frames)


class LeRobotReader(FormatReader):
    """A local LeRobot dataset folder, v3.0 or v2.x (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        if not is_lerobot(path):
            raise FileNotFoundError(f"{path}: no {INFO_FILE}; not a LeRobot dataset folder")
        info = json.loads((path / INFO_FILE).read_text())
        version = str(info.get("codebase_version", "?"))
        if version not in VERSIONS:
            raise ValueError(
                f"{path / INFO_FILE}: codebase_version {version!r}; this reader knows {VERSIONS}"
            )
        super().__init__(
            path,
            f"lerobot-{version}",
            float(info["fps"]) if "fps" in info else None,
            {k: info[k] for k in ("codebase_version", "robot_type", "fps") if k in info},
        )
        self.info = info
        self.version = version
        self._features = self._read_features(info.get("features", {}))
        self._episodes = self._read_episodes()
        self._cached: tuple[Path, Any, set[str]] | None = None

    # ------------------------------------------------------------------ metadata
    def _read_features(self, raw: dict[str, Any]) -> dict[str, Feature]:
        features = {}
        for key, spec in raw.items():
            dtype, shape = spec.get("dtype"), tuple(int(n) for n in spec.get("shape", ()))
            if key in _INDEX_COLUMNS:
                continue
            if dtype in ("video", "image"):
                if len(shape) == 3 and shape[0] in (1, 3, 4) and shape[-1] not in (1, 3, 4):
                    shape = (shape[1], shape[2], shape[0])  # some v2 datasets wrote (C, H, W)
                features[key] = Feature(shape, np.dtype(np.uint8), dtype)
            elif dtype in ("float32", "float64", "int64", "int32", "int16", "uint8", "bool"):
                features[key] = Feature(shape or (1,), np.dtype(dtype))
        return features

    def _read_episodes(self) -> list[dict[str, Any]]:
        if self.version == "v3.0":
            pq = require("pyarrow.parquet")
            files = sorted((self.path / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
            if not files:
                raise FileNotFoundError(
                    f"{self.path}: no meta/episodes/chunk-*/file-*.parquet (the v3.0 episode index)"
                )
            wanted = [c for c in pq.read_schema(files[0]).names if not c.startswith("stats/")]
            rows = [r for f in files for r in pq.read_table(f, columns=wanted).to_pylist()]
        else:
            index = self.path / "meta" / "episodes.jsonl"
            if not index.is_file():
                raise FileNotFoundError(f"{self.path}: no meta/episodes.jsonl (the v2 index)")
            rows = [json.loads(line) for line in index.read_text().splitlines() if line.strip()]
        rows.sort(key=lambda r: int(r["episode_index"]))
        tasks = sorted({t for r in rows for t in (r.get("tasks") or [])})
        if tasks:
            self.metadata["tasks"] = tasks
        return rows

    @property
    def features(self) -> dict[str, Feature]:
        return self._features

    @property
    def episode_names(self) -> list[str]:
        return [f"episode {int(r['episode_index'])}" for r in self._episodes]

    @property
    def episode_lengths(self) -> list[int]:
        return [int(r["length"]) for r in self._episodes]

    def default_obs_keys(self) -> list[str]:
        return [f"{k}={_obs_name(k)}" for k in self._features if k.startswith("observation.")]

    @property
    def default_action_key(self) -> str:
        return "action"

    # ------------------------------------------------------------------ frames
    def _template_fields(self, episode: dict[str, Any], prefix: str) -> dict[str, int]:
        index = int(episode["episode_index"])
        if self.version == "v3.0":
            return {
                "chunk_index": int(episode[f"{prefix}/chunk_index"]),
                "file_index": int(episode[f"{prefix}/file_index"]),
            }
        chunk = index // int(self.info.get("chunks_size", 1000))
        return {"episode_chunk": chunk, "episode_index": index}

    def _frame_table(self, episode: dict[str, Any], columns: list[str]) -> Any:
        """The episode's rows of the frame parquet (its file's table cached for the next)."""
        pq = require("pyarrow.parquet")
        pc = require("pyarrow.compute")
        file = self.path / self.info["data_path"].format(**self._template_fields(episode, "data"))
        if not file.is_file():
            raise FileNotFoundError(f"{self.path}: frame file {file} is missing")
        wanted = {*columns, "episode_index", "frame_index", "timestamp"}
        if self._cached is None or self._cached[0] != file or not wanted <= self._cached[2]:
            present = set(pq.read_schema(file).names)
            table = pq.read_table(file, columns=sorted(wanted & present))
            self._cached = (file, table, wanted)
        table = self._cached[1]
        table = table.filter(pc.equal(table["episode_index"], int(episode["episode_index"])))
        if "frame_index" in table.column_names:
            table = table.sort_by("frame_index")
        return table

    def read(self, index: int, keys: Iterable[str]) -> dict[str, np.ndarray]:
        episode = self._episodes[index]
        keys = list(keys)
        stored = [k for k in keys if self._features[k].kind != "video"]
        table = self._frame_table(episode, stored)
        out: dict[str, np.ndarray] = {}
        for key in stored:
            feature = self._features[key]
            if feature.kind == "image":
                out[key] = _png_frames(table[key])
            else:
                out[key] = _column_array(table[key], feature.shape, feature.dtype)
        if "timestamp" in table.column_names:
            timestamps = table["timestamp"].to_numpy().astype(np.float64)
        else:  # frames on the 1/fps grid
            timestamps = table["frame_index"].to_numpy() / (self.fps or 30.0)
        for key in keys:
            if self._features[key].kind == "video":
                out[key] = self._video(episode, key, timestamps)
        return out

    def _video(self, episode: dict[str, Any], key: str, timestamps: np.ndarray) -> np.ndarray:
        fields = self._template_fields(episode, f"videos/{key}")
        file = self.path / self.info["video_path"].format(video_key=key, **fields)
        start = float(episode.get(f"videos/{key}/from_timestamp", 0.0))
        codec = self.info["features"][key].get("info", {}).get("video.codec", "unknown")
        if not file.is_file():
            raise FileNotFoundError(f"{self.path}: video file {file} is missing")
        # Half a frame period: frames sit on the 1/fps grid, so this finds exactly one.
        return decode_frames(file, start + timestamps, codec, 0.5 / (self.fps or 30.0))

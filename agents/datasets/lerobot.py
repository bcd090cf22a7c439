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
decoded frames of one episode (resized as each is decoded when a size is asked for).

Checks (a `DatasetFormatError` naming the file): ``info.json`` parses and has the fields
read; the episode index has its columns, and each v3.0 episode's video span
(``from_timestamp`` .. ``to_timestamp``) is its length at ``fps`` and overlaps no other
episode's span in the same file; each episode's parquet rows are exactly its ``length``
frames (``frame_index`` 0 .. length - 1, ``index`` from ``dataset_from_index``); its
timestamps and video span lie inside its video. All from the index columns and file headers:
nothing is decoded twice.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from agents.common.resize import resize_frames
from agents.datasets.errors import DatasetFormatError, few
from agents.datasets.optional import require
from agents.datasets.reader import Feature, FormatReader
from agents.datasets.selection import parse_ids
from agents.datasets.video import VideoDecodeError, decode_frames

INFO_FILE = Path("meta") / "info.json"
#: The versions whose layout this reader knows.
VERSIONS = ("v2.0", "v2.1", "v3.0")
#: Bookkeeping columns of every frame table: never observations.
_INDEX_COLUMNS = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
#: ``info.json`` fields every version writes and this reader needs (``video_path`` too when a
#: feature is a video).
_INFO_FIELDS = ("codebase_version", "fps", "features", "data_path")
#: Columns of every v3.0 episode-index row (and per video key, `_VIDEO_COLUMNS`).
_EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index")
_VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp")


def is_lerobot(path: Path) -> bool:
    """Whether ``path`` is a LeRobot dataset folder (it has ``meta/info.json``)."""
    return (path / INFO_FILE).is_file()


def read_info(path: Path) -> dict[str, Any]:
    """``path/meta/info.json``, with the fields this reader needs.

    Raises:
        DatasetFormatError: If it is not JSON (naming the line and column), not an object,
            or lacks a field in `_INFO_FIELDS` (or ``video_path`` while a feature is a video).
    """
    file = path / INFO_FILE
    try:
        info = json.loads(file.read_text())
    except json.JSONDecodeError as err:
        raise DatasetFormatError(
            f"{file}: not valid JSON at line {err.lineno} column {err.colno} ({err.msg})"
        ) from None
    if not isinstance(info, dict):
        raise DatasetFormatError(f"{file}: expected a JSON object, got a {type(info).__name__}")
    missing = [field for field in _INFO_FIELDS if field not in info]
    if missing:
        raise DatasetFormatError(
            f"{file}: missing the field(s) {missing}; LeRobot's info.json has "
            f"{list(_INFO_FIELDS)} (and video_path when a feature is a video)"
        )
    if not isinstance(info["features"], dict):
        raise DatasetFormatError(f"{file}: 'features' must be an object of key -> spec")
    videos = [k for k, f in info["features"].items() if isinstance(f, dict) and
              f.get("dtype") == "video"]  # fmt: skip
    if videos and not isinstance(info.get("video_path"), str):
        raise DatasetFormatError(
            f"{file}: features {videos} are videos but 'video_path' is "
            f"{info.get('video_path')!r}; expected a path template such as "
            "'videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4'"
        )
    if not isinstance(info["fps"], (int, float)) or info["fps"] <= 0:
        raise DatasetFormatError(f"{file}: 'fps' must be a positive number, got {info['fps']!r}")
    return info


@contextlib.contextmanager
def _parquet_errors(file: Path) -> Iterator[None]:
    """pyarrow's errors for a file it cannot parse -> one naming the file."""
    pa = require("pyarrow")
    try:
        yield
    except (pa.ArrowException, OSError) as err:
        raise DatasetFormatError(
            f"{file}: not a readable parquet file ({type(err).__name__}: {err}); it may be "
            "truncated, e.g. by an interrupted download or copy"
        ) from None


def _entry_names(spec: dict[str, Any], shape: tuple[int, ...]) -> tuple[str, ...] | None:
    """A 1-D feature's entry names: LeRobot writes ``"names": [...]`` or one axis of them,
    ``{"motors": [...]}``; None when they do not name each entry."""
    names = spec.get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if (
        len(shape) == 1
        and isinstance(names, list)
        and len(names) == shape[0]
        and all(isinstance(n, str) for n in names)
    ):
        return tuple(names)
    return None


def _obs_name(key: str) -> str:
    """``observation.images.top`` -> ``images/top`` (our nested-key separator)."""
    return key.removeprefix("observation.").replace(".", "/")


def _column_array(column: Any, shape: tuple[int, ...], dtype: np.dtype, where: str) -> np.ndarray:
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
        raise DatasetFormatError(
            f"{where} holds {array.size} values for {rows} rows of shape {shape} (info.json): "
            "rows of unequal length or another shape"
        )
    return array.reshape(rows, *shape).astype(dtype, copy=False)


def _png_frames(column: Any, size: tuple[int, int] | None = None) -> np.ndarray:
    """An image column (structs of PNG ``bytes`` and ``path``) -> ``(T, H, W, C)`` uint8,
    each frame resized to ``size`` as it is decoded when given."""
    from PIL import Image

    frames = []
    for item in column.to_pylist():
        data = item["bytes"] if isinstance(item, dict) else item
        frame = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        frames.append(frame if size is None else resize_frames(frame, size))
    return np.stack(frames)


class LeRobotReader(FormatReader):
    """A local LeRobot dataset folder, v3.0 or v2.x (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        if not is_lerobot(path):
            raise FileNotFoundError(f"{path}: no {INFO_FILE}; not a LeRobot dataset folder")
        info = read_info(path)
        version = str(info["codebase_version"])
        if version not in VERSIONS:
            raise DatasetFormatError(
                f"{path / INFO_FILE}: codebase_version {version!r}; this reader knows {VERSIONS}"
            )
        super().__init__(
            path,
            f"lerobot-{version}",
            float(info["fps"]),
            {k: info[k] for k in ("codebase_version", "robot_type", "fps") if k in info},
        )
        self.info = info
        self.version = version
        self._features = self._read_features(info["features"])
        #: Each episode's index row and the file it came from (for messages).
        self._episodes, self._sources = self._read_episodes()
        if version == "v3.0":
            self._check_video_spans()
        self._splits = self._read_splits()
        self._cached: tuple[Path, Any, set[str]] | None = None

    # ------------------------------------------------------------------ metadata
    def _read_features(self, raw: dict[str, Any]) -> dict[str, Feature]:
        features = {}
        for key, spec in raw.items():
            shape = spec.get("shape", ()) if isinstance(spec, dict) else None
            if not isinstance(shape, (list, tuple)) or not all(isinstance(n, int) for n in shape):
                raise DatasetFormatError(
                    f"{self.path / INFO_FILE}: features[{key!r}] must be an object with a "
                    f"'dtype' and a 'shape' list of ints, got {spec!r}"
                )
            dtype, shape = spec.get("dtype"), tuple(shape)
            if key in _INDEX_COLUMNS:
                continue
            if dtype in ("video", "image"):
                if len(shape) == 3 and shape[0] in (1, 3, 4) and shape[-1] not in (1, 3, 4):
                    shape = (shape[1], shape[2], shape[0])  # some v2 datasets wrote (C, H, W)
                features[key] = Feature(shape, np.dtype(np.uint8), dtype)
            elif dtype in ("float32", "float64", "int64", "int32", "int16", "uint8", "bool"):
                shape = shape or (1,)
                features[key] = Feature(shape, np.dtype(dtype), names=_entry_names(spec, shape))
        return features

    def _read_episodes(self) -> tuple[list[dict[str, Any]], list[Path]]:
        """The episode index's rows sorted by ``episode_index``, and each one's file."""
        rows: list[tuple[dict[str, Any], Path]] = []
        if self.version == "v3.0":
            pq = require("pyarrow.parquet")
            files = sorted((self.path / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
            if not files:
                raise FileNotFoundError(
                    f"{self.path}: no meta/episodes/chunk-*/file-*.parquet (the v3.0 episode index)"
                )
            videos = [k for k, f in self._features.items() if f.kind == "video"]
            required = [*_EPISODE_COLUMNS,
                        *(f"videos/{k}/{c}" for k in videos for c in _VIDEO_COLUMNS)]  # fmt: skip
            for file in files:
                with _parquet_errors(file):
                    names = pq.read_schema(file).names
                    wanted = [c for c in names if not c.startswith("stats/")]
                    table = pq.read_table(file, columns=wanted)
                rows += [(row, file) for row in table.to_pylist()]
        else:
            file = self.path / "meta" / "episodes.jsonl"
            if not file.is_file():
                raise FileNotFoundError(f"{self.path}: no meta/episodes.jsonl (the v2 index)")
            required = ["episode_index", "length"]
            for number, line in enumerate(file.read_text().splitlines(), 1):
                if not line.strip():
                    continue
                try:
                    rows.append((json.loads(line), file))
                except json.JSONDecodeError as err:
                    raise DatasetFormatError(
                        f"{file}: line {number} is not valid JSON ({err.msg})"
                    ) from None
        for row, file in rows:
            missing = [c for c in required if row.get(c) is None]
            if missing:
                raise DatasetFormatError(
                    f"{file}: episode {row.get('episode_index', '?')} has no {missing}; each "
                    f"episode of a {self.version} index has {required}"
                )
            first, last = row.get("dataset_from_index"), row.get("dataset_to_index")
            if first is not None and last is not None and last - first != row["length"]:
                raise DatasetFormatError(
                    f"{file}: episode {row['episode_index']} has length {row['length']} but "
                    f"dataset_from_index {first} .. dataset_to_index {last} ({last - first} rows)"
                )
        rows.sort(key=lambda r: int(r[0]["episode_index"]))
        indices = [int(row["episode_index"]) for row, _ in rows]
        repeated = sorted({i for i in indices if indices.count(i) > 1})
        if repeated:
            raise DatasetFormatError(f"{self.path}: episode_index {repeated} listed more than once")
        tasks = sorted({t for row, _ in rows for t in (row.get("tasks") or [])})
        if tasks:
            self.metadata["tasks"] = tasks
        return [row for row, _ in rows], [file for _, file in rows]

    def _check_video_spans(self) -> None:
        """Each v3.0 episode's video span: its length at fps, inside no other's in the file.

        LeRobot writes ``to_timestamp = from_timestamp + length / fps``; half a frame period
        of slack absorbs float rounding. Reads only the episode index.
        """
        period, slack = 1.0 / self.fps, 0.5 / self.fps
        for key in (k for k, f in self._features.items() if f.kind == "video"):
            by_file: dict[tuple[int, int], list[tuple[float, float, int]]] = {}
            for i, (row, source) in enumerate(zip(self._episodes, self._sources, strict=True)):
                start = float(row[f"videos/{key}/from_timestamp"])
                frames = int(row["length"])
                end = row.get(f"videos/{key}/to_timestamp")
                end = start + frames * period if end is None else float(end)
                where = f"{source}: episode {row['episode_index']}'s {key} video"
                if start < -slack:
                    raise DatasetFormatError(f"{where} has from_timestamp {start:.4f} s < 0")
                if abs(end - start - frames * period) > slack:
                    raise DatasetFormatError(
                        f"{where} runs from_timestamp {start:.4f} .. to_timestamp {end:.4f} s "
                        f"({end - start:.4f} s), but its {frames} frames at {self.fps:g} fps "
                        f"take {frames * period:.4f} s"
                    )
                file = (int(row[f"videos/{key}/chunk_index"]), int(row[f"videos/{key}/file_index"]))
                by_file.setdefault(file, []).append((start, end, i))
            for (chunk, file_index), spans in by_file.items():
                spans.sort()
                for (_, end, i), (start, _, j) in itertools.pairwise(spans):
                    if start < end - slack:
                        a, b = (self._episodes[n]["episode_index"] for n in (i, j))
                        raise DatasetFormatError(
                            f"{self._sources[j]}: episode {b}'s {key} video starts at "
                            f"from_timestamp {start:.4f} s, inside episode {a}'s span (to "
                            f"{end:.4f} s) of videos/{key} chunk {chunk} file {file_index}: "
                            "two episodes would read the same frames"
                        )

    def _read_splits(self) -> dict[str, list[int]]:
        """``info["splits"]``: name -> ``"start:stop"`` of episode ids (LeRobot writes
        ``{"train": "0:<episodes>"}``)."""
        splits = {}
        for name, span in (self.info.get("splits") or {}).items():
            try:
                splits[name] = parse_ids(str(span))
            except ValueError:
                raise DatasetFormatError(
                    f"{self.path / INFO_FILE}: splits[{name!r}] is {span!r}; expected episode "
                    "ids 'start:stop' such as '0:40'"
                ) from None
        return splits

    @property
    def features(self) -> dict[str, Feature]:
        return self._features

    @property
    def episode_ids(self) -> list[int]:
        return [int(r["episode_index"]) for r in self._episodes]

    @property
    def splits(self) -> dict[str, list[int]]:
        return self._splits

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
    def _file(self, template: str, episode: dict[str, Any], prefix: str, **extra: str) -> Path:
        """The file ``info[template]`` names for ``episode`` (``prefix``: its index columns)."""
        index = int(episode["episode_index"])
        if self.version == "v3.0":
            fields: dict[str, Any] = {
                "chunk_index": int(episode[f"{prefix}/chunk_index"]),
                "file_index": int(episode[f"{prefix}/file_index"]),
            }
        else:
            chunk = index // int(self.info.get("chunks_size", 1000))
            fields = {"episode_chunk": chunk, "episode_index": index}
        try:
            return self.path / self.info[template].format(**fields, **extra)
        except (KeyError, IndexError, ValueError) as err:
            raise DatasetFormatError(
                f"{self.path / INFO_FILE}: {template} {self.info[template]!r} does not fit a "
                f"{self.version} dataset ({type(err).__name__}: {err}); its fields are "
                f"{sorted([*fields, *extra])}"
            ) from None

    def _frame_table(self, index: int, columns: list[str]) -> tuple[Any, Path]:
        """Episode ``index``'s rows of its frame parquet, checked against the episode index
        (the file's table cached for the next episode), and the file."""
        pq = require("pyarrow.parquet")
        pc = require("pyarrow.compute")
        episode = self._episodes[index]
        file = self._file("data_path", episode, "data")
        if not file.is_file():
            raise FileNotFoundError(f"{self.path}: frame file {file} is missing")
        wanted = {*columns, "episode_index", "frame_index", "index", "timestamp"}
        if self._cached is None or self._cached[0] != file or not wanted <= self._cached[2]:
            with _parquet_errors(file):
                present = set(pq.read_schema(file).names)
                if "episode_index" not in present:
                    raise DatasetFormatError(f"{file}: no episode_index column")
                table = pq.read_table(file, columns=sorted(wanted & present))
            self._cached = (file, table, wanted)
        table = self._cached[1]
        table = table.filter(pc.equal(table["episode_index"], int(episode["episode_index"])))
        if "frame_index" in table.column_names:
            table = table.sort_by("frame_index")
        self._check_rows(index, table, file)
        return table, file

    def _check_rows(self, index: int, table: Any, file: Path) -> None:
        """The rows are the episode's ``length`` frames in order, at its place in the index."""
        episode, source = self._episodes[index], self._sources[index]
        length, name = int(episode["length"]), f"episode {episode['episode_index']}"
        frames = (table["frame_index"].to_numpy() if "frame_index" in table.column_names
                  else np.arange(len(table)))  # fmt: skip
        if len(table) != length or not np.array_equal(frames, np.arange(length)):
            missing = np.setdiff1d(np.arange(length), frames)
            unexpected = len(frames) - (length - len(missing))
            detail = f"; frame_index {few(missing)} missing" if len(missing) else ""
            if unexpected:
                detail += f"; {unexpected} rows repeat a frame_index or lie past the length"
            raise DatasetFormatError(
                f"{file}: {name} has {len(table)} rows, its length in {source} is {length}{detail}"
            )
        first = episode.get("dataset_from_index")
        if first is not None and "index" in table.column_names and length:
            rows = table["index"].to_numpy()
            if not np.array_equal(rows, np.arange(first, first + length)):
                raise DatasetFormatError(
                    f"{file}: {name}'s rows have index {rows[0]} .. {rows[-1]}, {source} says "
                    f"dataset_from_index {first} .. dataset_to_index {first + length}"
                )

    def read(
        self, index: int, keys: Iterable[str], sizes: Mapping[str, tuple[int, int]] | None = None
    ) -> dict[str, np.ndarray]:
        episode = self._episodes[index]
        keys, sizes = list(keys), sizes or {}
        stored = [k for k in keys if self._features[k].kind != "video"]
        table, file = self._frame_table(index, stored)
        out: dict[str, np.ndarray] = {}
        for key in stored:
            feature = self._features[key]
            if feature.kind == "image":
                out[key] = _png_frames(table[key], sizes.get(key))
            else:
                where = f"{file}: episode {episode['episode_index']}'s {key!r} column"
                out[key] = _column_array(table[key], feature.shape, feature.dtype, where)
        videos = [k for k in keys if self._features[k].kind == "video"]
        if not videos:
            return out
        if "timestamp" in table.column_names:
            timestamps = table["timestamp"].to_numpy().astype(np.float64)
        else:  # frames on the 1/fps grid
            timestamps = np.arange(len(table)) / self.fps
        slack, length = 0.5 / self.fps, int(episode["length"])
        if length and (timestamps[0] < -slack or timestamps[-1] > (length - 1) / self.fps + slack):
            raise DatasetFormatError(
                f"{file}: episode {episode['episode_index']}'s timestamps run "
                f"{timestamps[0]:.4f} .. {timestamps[-1]:.4f} s, outside its {length} frames at "
                f"{self.fps:g} fps (0 .. {(length - 1) / self.fps:.4f} s)"
            )
        for key in videos:
            out[key] = self._video(index, key, timestamps, sizes.get(key))
        return out

    def _video(
        self, index: int, key: str, timestamps: np.ndarray, size: tuple[int, int] | None
    ) -> np.ndarray:
        episode = self._episodes[index]
        file = self._file("video_path", episode, f"videos/{key}", video_key=key)
        start = float(episode.get(f"videos/{key}/from_timestamp", 0.0))
        codec = self.info["features"][key].get("info", {}).get("video.codec", "unknown")
        if not file.is_file():
            raise FileNotFoundError(f"{self.path}: video file {file} is missing")
        try:
            # Half a frame period: frames sit on the 1/fps grid, so this finds exactly one.
            return decode_frames(file, start + timestamps, codec, 0.5 / self.fps, size)
        except VideoDecodeError as err:
            raise VideoDecodeError(
                f"{err} (episode {episode['episode_index']}'s {key} from from_timestamp "
                f"{start:.4f} s, {self._sources[index]})"
            ) from None

"""Camera frames on disk: a uint8 ``.npy`` file per (dataset, camera, size), read per batch.

A dataset of 480x640 cameras does not fit in memory as uint8 (LeRobot's
``aloha_sim_insertion_human``: 50 episodes x 500 frames, about 21 GiB). With a frame store
each camera's frames, resized (`agents.common.resize`), are written once to a cache file and
training reads only the rows of each batch:

- `FrameStore`: a read-only array-like over one ``.npy`` file (``shape``, ``dtype``,
  ``store[rows]`` for ints, slices and integer arrays of any shape). A gather reads just the
  rows asked for (consecutive rows in one read) into a fresh array, so the
  process holds a batch's frames, not the file: the kernel's page cache keeps the rows read
  often and gives them back under memory pressure, and they are no part of the process's
  resident set (a ``np.memmap`` maps every page it has touched into it).
- `FrameCache`: where stores live. A store's name holds a hash of what it was built from
  (the dataset's resolved path, the key spec, the episodes selected, the minimum episode
  length, the size) and of the source's files (relative path, size, mtime): a dataset
  changed on disk gives a new name, so its frames are built again and the stale file is
  removed. A store is written to a temporary file beside its final name and renamed into
  place once complete (`FrameStoreWriter`), so a killed build leaves no file under the final
  name; the next build in the folder removes what it left.

The default folder is ``$COT_GYM_CACHE/frames``, else ``$XDG_CACHE_HOME/cot-gym/frames``,
else ``~/.cache/cot-gym/frames``: outside the dataset, whose files the fingerprint reads.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.common.resize import ParsedImageSize, resized_shape

if TYPE_CHECKING:
    from agents.datasets.source import DatasetSource

#: The suffix of a store being written; renamed to ``.npy`` once complete.
_PARTIAL = ".partial"
#: Part of every store's identity: a change to how frames are decoded or resized bumps it.
STORE_VERSION = 1


def default_cache_dir() -> Path:
    """``$COT_GYM_CACHE/frames``, else ``$XDG_CACHE_HOME/cot-gym/frames``, else
    ``~/.cache/cot-gym/frames``."""
    root = os.environ.get("COT_GYM_CACHE")
    if root:
        return Path(root) / "frames"
    cache = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(cache) / "cot-gym" / "frames"


def _read_header(path: Path) -> tuple[tuple[int, ...], np.dtype, int]:
    """A ``.npy`` file's shape, dtype and data offset (bytes), from its header alone."""
    with open(path, "rb") as file:
        try:
            version = np.lib.format.read_magic(file)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(file)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(file)
        except ValueError as err:
            raise ValueError(f"{path}: not a .npy frame store ({err})") from None
        offset = file.tell()
    if fortran:
        raise ValueError(f"{path}: a frame store holds C-ordered rows, this file is Fortran")
    expected = offset + int(np.prod(shape)) * dtype.itemsize
    if path.stat().st_size != expected:
        raise ValueError(
            f"{path}: {path.stat().st_size} bytes, its header {shape} {dtype} needs {expected}"
        )
    return tuple(shape), dtype, offset


class FrameStore:
    """Read-only ``(N, H, W, C)`` uint8 frames in a ``.npy`` file, gathered by row.

    ``store[rows]`` gives what ``array[rows]`` would for ``rows`` an int, a slice or an
    integer array of any shape (``(B, n_obs_steps)`` windows: ``(B, n_obs_steps, H, W,
    C)``), reading only those rows. ``np.asarray(store)`` reads every row.

    Args:
        path: A ``.npy`` file (as `FrameStoreWriter` writes).

    Raises:
        ValueError: If the file is not a complete C-ordered ``.npy`` file.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.shape, self.dtype, self._offset = _read_header(self.path)
        self._row_bytes = int(np.prod(self.shape[1:])) * self.dtype.itemsize
        self._file = open(self.path, "rb", buffering=0)
        self._lock = threading.Lock()  # a seek and its read go together

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def nbytes(self) -> int:
        return self.shape[0] * self._row_bytes

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"FrameStore({str(self.path)!r}, shape={self.shape}, dtype={self.dtype})"

    def __getitem__(self, index: Any) -> np.ndarray:
        if isinstance(index, (int, np.integer)) and not isinstance(index, bool):
            return self._gather(np.asarray([index]))[0]
        if isinstance(index, slice):
            return self._gather(np.arange(*index.indices(len(self))))
        rows = np.asarray(index)
        if rows.dtype.kind not in "iu":
            raise TypeError(
                f"FrameStore rows must be an int, a slice or an integer array, got {rows.dtype}"
            )
        return self._gather(rows)

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        frames = self[:]
        return frames if dtype is None else frames.astype(dtype, copy=False)

    def _gather(self, rows: np.ndarray) -> np.ndarray:
        """``rows`` (any shape) -> ``(*rows.shape, H, W, C)``, each distinct row read once."""
        n = len(self)
        if rows.size and (rows.min() < -n or rows.max() >= n):
            raise IndexError(f"rows {rows.min()} .. {rows.max()} out of range for {n} frames")
        rows = np.where(rows < 0, rows + n, rows)
        unique, inverse = np.unique(rows.ravel(), return_inverse=True)
        out = np.empty((len(unique), *self.shape[1:]), self.dtype)
        buffer = memoryview(out.reshape(-1).view(np.uint8))
        # Runs of consecutive rows are one read each.
        breaks = np.flatnonzero(np.diff(unique) != 1) + 1
        for first, last in zip(np.r_[0, breaks], np.r_[breaks, len(unique)], strict=True):
            self._read_into(buffer[first * self._row_bytes : last * self._row_bytes],
                            self._offset + int(unique[first]) * self._row_bytes)  # fmt: skip
        if len(unique) == rows.size and np.array_equal(unique, rows.ravel()):
            return out.reshape(*rows.shape, *self.shape[1:])
        return out[inverse].reshape(*rows.shape, *self.shape[1:])

    def _read_into(self, view: memoryview, offset: int) -> None:
        with self._lock:
            self._file.seek(offset)
            while len(view):
                got = self._file.readinto(view)
                if not got:
                    raise OSError(f"{self.path}: ended early at byte {offset} (truncated?)")
                view, offset = view[got:], offset + got

    # A DataLoader worker gets its own file (pickling reopens it by path).
    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["path"])

    def __del__(self) -> None:
        file = getattr(self, "_file", None)
        if file is not None:
            file.close()


class FrameStoreWriter:
    """Writes ``rows`` frames of ``row_shape`` uint8 to ``path``, atomically.

    Frames are appended in order (`append`) with plain writes to ``<path>.<pid>.partial``;
    `close` checks that exactly ``rows`` came, syncs the file and renames it to ``path``.
    Leaving the ``with`` block by an exception removes the partial file; a killed process
    leaves it, under a name no reader opens.
    """

    def __init__(self, path: Path, rows: int, row_shape: tuple[int, ...]) -> None:
        self.path, self.rows, self.row_shape = Path(path), rows, tuple(row_shape)
        self.filled = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = self.path.with_name(f"{self.path.name}.{os.getpid()}{_PARTIAL}")
        self._file = open(self.partial, "wb")
        header = {"descr": np.lib.format.dtype_to_descr(np.dtype(np.uint8)),
                  "fortran_order": False, "shape": (rows, *self.row_shape)}  # fmt: skip
        np.lib.format.write_array_header_1_0(self._file, header)

    def append(self, frames: np.ndarray) -> None:
        """Append ``(T, *row_shape)`` uint8 frames."""
        if frames.dtype != np.uint8 or tuple(frames.shape[1:]) != self.row_shape:
            raise ValueError(
                f"{self.path}: frames must be uint8 (T, {', '.join(map(str, self.row_shape))}), "
                f"got {frames.dtype} {frames.shape}"
            )
        if self.filled + len(frames) > self.rows:
            raise ValueError(f"{self.path}: more than the {self.rows} frames announced")
        self._file.write(np.ascontiguousarray(frames).data)
        self.filled += len(frames)

    def close(self) -> FrameStore:
        """Complete the file and move it into place; returns the store."""
        if self.filled != self.rows:
            raise ValueError(f"{self.path}: {self.filled} frames written of {self.rows}")
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self.partial, self.path)
        return FrameStore(self.path)

    def abort(self) -> None:
        self._file.close()
        self.partial.unlink(missing_ok=True)

    def __enter__(self) -> FrameStoreWriter:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is not None:
            self.abort()


def source_fingerprint(path: Path, skip: Path | None = None) -> list[tuple[str, int, int]]:
    """``(relative path, size, mtime_ns)`` of the file ``path`` or every file under the folder
    ``path`` (those under ``skip``, a cache inside it, left out), sorted."""
    path = Path(path)
    if path.is_file():
        stat = path.stat()
        return [(path.name, stat.st_size, stat.st_mtime_ns)]
    skip = skip.resolve() if skip is not None else None
    files = []
    for file in path.rglob("*"):
        if not file.is_file() or (skip is not None and file.resolve().is_relative_to(skip)):
            continue
        stat = file.stat()
        files.append((file.relative_to(path).as_posix(), stat.st_size, stat.st_mtime_ns))
    return sorted(files)


def _digest(value: Any) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:16]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_")[:60] or "dataset"


class FrameCache:
    """The folder of frame stores (default `default_cache_dir`), one file per (dataset,
    camera, size); see the module docstring for the names and when a store is rebuilt.

    Args:
        folder: Where stores are written; created when the first is.
    """

    def __init__(self, folder: str | os.PathLike | None = None) -> None:
        self.folder = Path(folder) if folder is not None else default_cache_dir()

    def stores_for(
        self, source: DatasetSource, min_length: int, image_size: ParsedImageSize | None
    ) -> dict[str, tuple[Path, tuple[int, ...]]]:
        """Each camera of ``source``: its store's path and per-step shape ``(H, W, C)`` for
        the episodes of at least ``min_length`` steps, resized to ``image_size``."""
        reader = source.reader
        fingerprint = source_fingerprint(reader.path, skip=self.folder)
        shapes = source.obs_shapes
        out = {}
        for spec in source.obs_specs:
            if spec.name not in source.image_names:
                continue
            shape = resized_shape(image_size, spec.name, shapes[spec.name])
            identity = {
                "version": STORE_VERSION,
                "path": str(Path(reader.path).resolve()),
                "format": reader.format,
                "filter": reader.metadata.get("filter"),
                "key": str(spec),
                "episodes": source.episode_ids,
                "min_length": min_length,
                "shape": list(shape),
            }
            out[spec.name] = (self.path_for(reader.path, identity, fingerprint), shape)
        return out

    def path_for(self, source: Path, identity: Mapping[str, Any], fingerprint: Iterable) -> Path:
        """The store of ``identity`` (what the frames are, JSON-able) read from ``source``,
        whose files are ``fingerprint`` (`source_fingerprint`)."""
        name = f"{_slug(source.name)}.{_slug(str(identity.get('key', '')))}"
        return self.folder / f"{name}.{_digest(identity)}.{_digest(list(fingerprint))}.npy"

    def open(self, path: Path, rows: int, row_shape: tuple[int, ...]) -> FrameStore | None:
        """The complete store at ``path`` if it holds ``rows`` frames of ``row_shape``, else
        None (missing, or of another shape: built again)."""
        if not path.is_file():
            return None
        try:
            store = FrameStore(path)
        except ValueError:
            return None
        return store if store.shape == (rows, *row_shape) and store.dtype == np.uint8 else None

    def writer(self, path: Path, rows: int, row_shape: tuple[int, ...]) -> FrameStoreWriter:
        """A writer of the store at ``path``; stores of the same identity built from older
        files, and the partial files of builds whose process is gone, are removed first."""
        self._remove_stale(path)
        return FrameStoreWriter(path, rows, row_shape)

    def _remove_stale(self, path: Path) -> None:
        if not self.folder.is_dir():
            return
        for partial in self.folder.glob(f"*{_PARTIAL}"):
            pid = partial.name[: -len(_PARTIAL)].rsplit(".", 1)[-1]
            if not (pid.isdigit() and _alive(int(pid))):  # else: being built now
                partial.unlink(missing_ok=True)
        identity = path.name.rsplit(".", 2)[0]  # drop ".<fingerprint>.npy"
        for other in self.folder.glob(f"{identity}.*.npy"):
            if other != path:
                other.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True

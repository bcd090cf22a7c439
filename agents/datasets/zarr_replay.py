"""Diffusion Policy zarr replay buffers (``ReplayBuffer``), zarr format v2 or v3.

Layout (what ``diffusion_policy.common.replay_buffer.ReplayBuffer`` writes): ``data/<key>``,
arrays of all episodes concatenated along time (push-T: ``img (N, 96, 96, 3)``, ``state
(N, 5)`` = agent xy, block xy, block angle, ``keypoint (N, 9, 2)``, ``action (N, 2)``), and
``meta/episode_ends (E,)``, each episode's exclusive end row. A folder (``*.zarr``) or a
zipped store (``*.zarr.zip``).

Memory: one episode's rows of the keys asked for, read chunk by chunk from the store.

Diffusion Policy's image caches (``*.zarr.zip``) compress frames with imagecodecs' Jpeg2k
numcodecs codec; with ``imagecodecs`` installed (in the ``datasets`` extra) its codecs are
registered before a store is opened. A store that is not a replay buffer, one compressed with
a codec numcodecs lacks and a truncated zip are each a `DatasetFormatError` naming the path.
"""

from __future__ import annotations

import functools
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from agents.datasets.errors import DatasetFormatError
from agents.datasets.optional import require
from agents.datasets.reader import Feature, FormatReader

_ENDS = "meta/episode_ends"
#: A zarr group's metadata file in format v2 and v3.
_GROUP_FILES = (".zgroup", "zarr.json")
_LAYOUT = f"the data/<key> arrays and {_ENDS} Diffusion Policy's ReplayBuffer writes"


def is_zarr_replay(path: Path) -> bool:
    """Whether ``path`` is a zarr store: a folder holding zarr group metadata or named
    ``*.zarr``, or a ``*.zarr.zip`` file. The replay buffer is the one zarr layout read here,
    so `ZarrReplayReader` says what another store lacks."""
    if path.is_file():
        return path.name.endswith(".zarr.zip")
    return path.is_dir() and (
        path.suffix == ".zarr" or any((path / name).is_file() for name in _GROUP_FILES)
    )


@functools.cache
def _register_image_codecs() -> bool:
    """Register imagecodecs' numcodecs codecs (Jpeg2k, ...) where it is installed: whether."""
    try:
        from imagecodecs.numcodecs import register_codecs
    except ImportError:
        return False
    register_codecs(verbose=False)  # adds only codecs numcodecs does not have yet
    return True


def _codec_error(path: Path, err: ValueError) -> DatasetFormatError:
    """numcodecs' "codec not available: 'id'" -> what to install for it."""
    codec = str(err).rpartition(":")[2].strip(" '\"")
    if _register_image_codecs():
        hint = "neither numcodecs nor the installed imagecodecs provides it"
    else:
        hint = (
            "numcodecs does not provide it; Diffusion Policy's image caches need imagecodecs' "
            "Jpeg2k: `pip install imagecodecs` (in `pip install cot-gym[datasets]`)"
        )
    return DatasetFormatError(f"{path}: its arrays are compressed with the {codec!r} codec; {hint}")


def _open(path: Path) -> Any:
    """The store's root ``zarr.Group`` (read-only)."""
    zarr = require("zarr")
    _register_image_codecs()
    if path.is_dir():
        if not any((path / name).is_file() for name in _GROUP_FILES):
            raise DatasetFormatError(
                f"{path}: a folder without zarr group metadata (.zgroup or zarr.json), so not "
                f"a zarr store; a Diffusion Policy replay buffer is one holding {_LAYOUT}"
            )
        return zarr.open_group(str(path), mode="r")
    try:
        return zarr.open_group(zarr.storage.ZipStore(path, mode="r"), mode="r")
    except zipfile.BadZipFile as err:
        raise DatasetFormatError(
            f"{path}: not a readable zip file ({err}); it may be truncated, e.g. by an "
            "interrupted download or copy"
        ) from None


class ZarrReplayReader(FormatReader):
    """A Diffusion Policy replay buffer (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        root = _open(path)
        try:
            keys = sorted(root["data"].array_keys()) if "data" in root else []
            ends = root[_ENDS][:] if _ENDS in root else None
        except ValueError as err:
            if "codec not available" not in str(err):  # numcodecs' UnknownCodecError
                raise
            raise _codec_error(path, err) from None
        if not keys or ends is None:
            raise DatasetFormatError(
                f"{path}: a zarr store without {_LAYOUT} (it holds "
                f"{sorted(root.group_keys()) + sorted(root.array_keys()) or 'nothing'}"
                f"{'; data/ holds no arrays' if 'data' in root and not keys else ''})"
            )
        self._root = root
        self._ends = np.asarray(ends, dtype=np.int64)
        data = root["data"]
        self._features = {}
        for key in keys:
            array = data[key]
            kind = "image" if len(array.shape) == 4 and array.shape[-1] in (1, 3, 4) else "array"
            self._features[key] = Feature(tuple(array.shape[1:]) or (1,), array.dtype, kind)
        n_rows = {data[k].shape[0] for k in self._features}
        if self._ends.size and (np.any(np.diff(self._ends) < 0) or max(n_rows) < self._ends[-1]):
            raise DatasetFormatError(
                f"{path}: {_ENDS} {self._ends[:5].tolist()}... must increase and end at or "
                f"before the data's {max(n_rows)} rows"
            )
        # zarr 2 (Python 3.10) reads only format 2 and has no metadata object.
        zarr_format = getattr(getattr(root, "metadata", None), "zarr_format", 2)
        super().__init__(path, f"zarr-replay-v{zarr_format}", None, {"zarr_format": zarr_format})

    @property
    def features(self) -> dict[str, Feature]:
        return self._features

    @property
    def episode_names(self) -> list[str]:
        return [f"episode {i}" for i in range(len(self._ends))]

    @property
    def episode_lengths(self) -> list[int]:
        return np.diff(self._ends, prepend=0).tolist()

    def default_obs_keys(self) -> list[str]:
        return [k for k in self._features if k != "action"]

    @property
    def default_action_key(self) -> str:
        return "action"

    def read(
        self, index: int, keys: Iterable[str], sizes: Mapping[str, tuple[int, int]] | None = None
    ) -> dict[str, np.ndarray]:
        start = int(self._ends[index - 1]) if index > 0 else 0
        end = int(self._ends[index])
        data = self._root["data"]
        return {key: np.asarray(data[key][start:end]) for key in keys}

"""Diffusion Policy zarr replay buffers (``ReplayBuffer``), zarr format v2 or v3.

Layout (what ``diffusion_policy.common.replay_buffer.ReplayBuffer`` writes): ``data/<key>``,
arrays of all episodes concatenated along time (push-T: ``img (N, 96, 96, 3)``, ``state
(N, 5)`` = agent xy, block xy, block angle, ``keypoint (N, 9, 2)``, ``action (N, 2)``), and
``meta/episode_ends (E,)``, each episode's exclusive end row. A folder (``*.zarr``) or a
zipped store (``*.zarr.zip``).

Memory: one episode's rows of the keys asked for, read chunk by chunk from the store.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from agents.datasets.optional import require
from agents.datasets.reader import Feature, FormatReader

_ENDS = "meta/episode_ends"


def is_zarr_replay(path: Path) -> bool:
    """Whether ``path`` looks like a replay buffer: a zarr v2 / v3 group with ``data`` and
    ``meta/episode_ends``, or a ``.zarr.zip`` file."""
    if path.is_file():
        return path.name.endswith(".zarr.zip")
    meta = path / "meta" / "episode_ends"
    return (path / "data").is_dir() and (
        (meta / ".zarray").is_file() or (meta / "zarr.json").is_file()
    )


def _open(path: Path) -> Any:
    """The store's root ``zarr.Group`` (read-only)."""
    zarr = require("zarr")
    if path.is_file():
        return zarr.open_group(zarr.storage.ZipStore(path, mode="r"), mode="r")
    return zarr.open_group(str(path), mode="r")


class ZarrReplayReader(FormatReader):
    """A Diffusion Policy replay buffer (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        root = _open(path)
        if "data" not in root or _ENDS not in root:
            raise ValueError(
                f"{path}: not a Diffusion Policy replay buffer (expected data/<key> arrays and "
                f"{_ENDS}; it has {sorted(root)})"
            )
        self._root = root
        self._ends = np.asarray(root[_ENDS][:], dtype=np.int64)
        data = root["data"]
        self._features = {}
        for key in sorted(data.array_keys()):
            array = data[key]
            kind = "image" if len(array.shape) == 4 and array.shape[-1] in (1, 3, 4) else "array"
            self._features[key] = Feature(tuple(array.shape[1:]) or (1,), array.dtype, kind)
        n_rows = {data[k].shape[0] for k in self._features}
        if self._ends.size and (np.any(np.diff(self._ends) < 0) or max(n_rows) < self._ends[-1]):
            raise ValueError(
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

    def read(self, index: int, keys: Iterable[str]) -> dict[str, np.ndarray]:
        start = int(self._ends[index - 1]) if index > 0 else 0
        end = int(self._ends[index])
        data = self._root["data"]
        return {key: np.asarray(data[key][start:end]) for key in keys}

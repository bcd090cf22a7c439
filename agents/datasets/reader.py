"""What every format reader offers: its features, its episodes one at a time, its metadata.

A reader knows one file layout (`agents.datasets.lerobot`, `agents.datasets.robomimic`,
`agents.datasets.zarr_replay`); choosing and renaming keys, checks and dropping episodes is
`agents.datasets.source`'s work, the same for every format.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Feature:
    """One array a dataset stores per step.

    Attributes:
        shape: Per-step shape (images ``(H, W, C)``).
        dtype: Its numpy dtype as stored (``uint8`` for decoded video).
        kind: ``"video"``, ``"image"`` or ``"array"``.
        names: The names of a 1-D array's entries where the dataset records them (LeRobot's
            ``names``), for key specs such as ``state[x,y]``; else None.
    """

    shape: tuple[int, ...]
    dtype: np.dtype
    kind: str = "array"
    names: tuple[str, ...] | None = None


class FormatReader(ABC):
    """A dataset on disk in one ecosystem's layout, read episode by episode.

    Attributes:
        path: The dataset's folder or file.
        format: The layout's name, e.g. ``"lerobot-v3.0"``.
        fps: Frames per second when the layout records it, else None.
        metadata: What the layout says about the data (env args, robot, tasks), JSON-able.
    """

    def __init__(
        self, path: Path, format: str, fps: float | None, metadata: dict[str, Any]
    ) -> None:
        self.path, self.format, self.fps, self.metadata = path, format, fps, metadata

    @property
    @abstractmethod
    def features(self) -> dict[str, Feature]:
        """Every per-step array by key (observations and actions alike)."""

    @property
    @abstractmethod
    def episode_names(self) -> list[str]:
        """One name per episode, in reading order, as the format names them (``demo_3``)."""

    @property
    @abstractmethod
    def episode_lengths(self) -> list[int]:
        """Steps of each episode, from the layout's index (no frames read)."""

    @property
    def episode_ids(self) -> list[int]:
        """Each episode's id, in reading order, as `agents.datasets.selection` selects them:
        the number the format gives it, else its position."""
        return list(range(len(self.episode_names)))

    @property
    def splits(self) -> dict[str, list[int]]:
        """The subsets of episode ids the dataset names (LeRobot's ``info["splits"]``,
        robomimic's masks); none by default."""
        return {}

    @abstractmethod
    def default_obs_keys(self) -> list[str]:
        """The observation key specs (`agents.datasets.keys`) used when none are given."""

    @property
    @abstractmethod
    def default_action_key(self) -> str:
        """The key holding actions in this layout."""

    @abstractmethod
    def read(
        self, index: int, keys: Iterable[str], sizes: Mapping[str, tuple[int, int]] | None = None
    ) -> dict[str, np.ndarray]:
        """Episode ``index``'s arrays for ``keys`` (features), each ``(T, *shape)``.

        ``sizes``: the ``(H, W)`` some image keys are wanted at. A reader that decodes frames
        one at a time (LeRobot's video and PNG) resizes each as it comes, so the episode is
        never held at its stored size; one that reads whole arrays (HDF5, zarr) returns them
        as stored and `agents.datasets.source.DatasetSource` resizes them.
        """

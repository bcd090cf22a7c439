"""robomimic / MimicGen HDF5 files, read with h5py.

Layout (robomimic's ``dataset_states_to_obs.py`` and MimicGen's generators write it):
``data`` (attrs ``total`` and ``env_args``, a JSON string naming the env and its kwargs),
``data/demo_<i>`` (attr ``num_samples``) holding ``actions (T, A)``, ``obs/<key> (T, ...)``,
``next_obs/<key>``, ``rewards``, ``dones``, ``states``; and ``mask/<filter>``, arrays of
demo names (bytes) such as ``train`` / ``valid`` or MimicGen's ``20_percent``.

Memory: one demo's arrays at a time, read from the open file.

A file h5py cannot open or read (a truncated download) and one without ``data/demo_<i>``
groups are each a `DatasetFormatError` naming the file.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from agents.datasets.errors import DatasetFormatError
from agents.datasets.reader import Feature, FormatReader

_DEMO = re.compile(r"^demo_(\d+)$")


def is_robomimic(path: Path) -> bool:
    """Whether ``path`` is an HDF5 file (by its signature). robomimic's is the one single-file
    HDF5 layout read here, so `RobomimicReader` says what a damaged or foreign one lacks."""
    return path.is_file() and h5py.is_hdf5(path)


def _unreadable(path: Path, err: OSError, what: str = "this HDF5 file") -> DatasetFormatError:
    return DatasetFormatError(
        f"{path}: h5py cannot read {what} ({err}); the file may be truncated, e.g. by an "
        "interrupted download or copy"
    )


def _demos(
    path: Path, file: h5py.File, filter_key: str | None
) -> tuple[list[str], dict[str, Any], dict[str, list[int]]]:
    """The demo names in order (those of ``mask/<filter_key>``), the file's metadata and its
    masks as demo numbers."""
    data = file.get("data")
    demos = [k for k in data if _DEMO.match(k)] if isinstance(data, h5py.Group) else []
    if not demos:
        raise DatasetFormatError(
            f"{path}: not a robomimic HDF5 file: no data/demo_<i> groups (it holds "
            f"{sorted(file) or 'nothing'})"
        )
    demos.sort(key=lambda k: int(k[5:]))
    masks = {name: {_text(n) for n in file["mask"][name][()]} for name in file.get("mask", {})}
    if filter_key is not None:
        if filter_key not in masks:
            raise KeyError(
                f"{path}: no mask/{filter_key}; its filters are {sorted(masks) or 'none'}"
            )
        demos = [d for d in demos if d in masks[filter_key]]
    metadata: dict[str, Any] = {"filters": sorted(masks), "filter": filter_key}
    if "env_args" in data.attrs:
        try:
            metadata["env_args"] = json.loads(_text(data.attrs["env_args"]))
        except json.JSONDecodeError as err:
            raise DatasetFormatError(
                f"{path}: data.attrs['env_args'] is not JSON ({err})"
            ) from None
    splits = {name: sorted(int(d[5:]) for d in names if _DEMO.match(d))
              for name, names in masks.items()}  # fmt: skip
    return demos, metadata, splits


class RobomimicReader(FormatReader):
    """A robomimic / MimicGen HDF5 file; ``filter_key`` keeps the demos of ``mask/<filter>``."""

    def __init__(self, path: str | Path, filter_key: str | None = None) -> None:
        path = Path(path)
        try:
            with h5py.File(path, "r") as file:
                demos, metadata, self._splits = _demos(path, file, filter_key)
                data = file["data"]
                missing = [d for d in demos if "actions" not in data[d]]
                if missing:
                    raise DatasetFormatError(f"{path}: data/{missing[0]} has no actions array")
                self._lengths = [int(data[d]["actions"].shape[0]) for d in demos]
                self._features = _features(data[demos[0]]) if demos else {}
        except OSError as err:  # h5py: unopenable (truncated) file, unreadable metadata
            raise _unreadable(path, err) from None
        super().__init__(path, "robomimic", _fps(metadata.get("env_args")), metadata)
        self._demos = demos

    @property
    def features(self) -> dict[str, Feature]:
        return self._features

    @property
    def episode_names(self) -> list[str]:
        return list(self._demos)

    @property
    def episode_ids(self) -> list[int]:
        return [int(d[5:]) for d in self._demos]

    @property
    def splits(self) -> dict[str, list[int]]:
        """``mask/<name>`` as demo numbers."""
        return self._splits

    @property
    def episode_lengths(self) -> list[int]:
        return list(self._lengths)

    def default_obs_keys(self) -> list[str]:
        return [f"{k}={k.removeprefix('obs/')}" for k in self._features if k.startswith("obs/")]

    @property
    def default_action_key(self) -> str:
        return "actions"

    def read(
        self, index: int, keys: Iterable[str], sizes: Mapping[str, tuple[int, int]] | None = None
    ) -> dict[str, np.ndarray]:
        with h5py.File(self.path, "r") as file:
            demo = file["data"][self._demos[index]]
            out = {}
            for key in keys:
                if key not in demo:
                    raise KeyError(f"{self.path}: {self._demos[index]} has no {key!r}")
                try:
                    out[key] = demo[key][()]
                except OSError as err:
                    raise _unreadable(self.path, err, f"{self._demos[index]}/{key}") from None
            return out


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _features(demo: h5py.Group) -> dict[str, Feature]:
    """Per-step arrays of one demo: ``actions``, ``obs/<key>`` (the first demo's keys)."""
    features = {}
    for name in ("actions", "rewards", "dones"):
        if name in demo:
            features[name] = Feature(demo[name].shape[1:] or (1,), demo[name].dtype)
    for group in ("obs",):
        for key, value in demo.get(group, {}).items():
            kind = "image" if value.dtype == np.uint8 and value.ndim == 4 else "array"
            features[f"{group}/{key}"] = Feature(value.shape[1:] or (1,), value.dtype, kind)
    return features


def _fps(env_args: dict[str, Any] | None) -> float | None:
    """robosuite's ``control_freq`` (Hz) when the env args record it."""
    if not env_args:
        return None
    freq = env_args.get("env_kwargs", {}).get("control_freq")
    return float(freq) if freq else None

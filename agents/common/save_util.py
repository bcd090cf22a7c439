"""Agent archives: one zip of JSON metadata and torch state files, written atomically."""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

#: Bumped whenever the archive layout changes; `load` refuses versions it does not know.
FORMAT_VERSION = 1
METADATA = "data.json"


def space_to_json(space: gym.Space | None) -> dict[str, Any] | None:
    """Box and Dict spaces as JSON (bounds kept exactly: float64 round-trips through JSON)."""
    if space is None:
        return None
    if isinstance(space, gym.spaces.Box):
        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": str(space.dtype),
            "low": np.asarray(space.low, dtype=np.float64).tolist(),
            "high": np.asarray(space.high, dtype=np.float64).tolist(),
        }
    if isinstance(space, gym.spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_to_json(s) for k, s in space.spaces.items()}}
    raise TypeError(f"only Box and Dict spaces are supported, got {type(space).__name__}")


def space_from_json(data: dict[str, Any] | None) -> gym.Space | None:
    if data is None:
        return None
    if data["type"] == "Box":
        dtype = np.dtype(data["dtype"])
        return gym.spaces.Box(
            np.asarray(data["low"], dtype=dtype),
            np.asarray(data["high"], dtype=dtype),
            shape=tuple(data["shape"]),
            dtype=dtype,
        )
    if data["type"] == "Dict":
        return gym.spaces.Dict({k: space_from_json(v) for k, v in data["spaces"].items()})
    raise ValueError(f"unknown space type {data['type']!r} in archive")


def save_archive(path: str | os.PathLike, metadata: dict[str, Any], states: dict[str, Any]) -> Path:
    """Write ``metadata`` (JSON) and each ``states[name]`` (``torch.save``) to a zip.

    The zip is written to a temporary file next to ``path`` and renamed over it, so an
    interrupted save never leaves a truncated archive (nor destroys an earlier one).
    A path without a suffix gets ``.zip``, as in Stable-Baselines3.
    """
    path = Path(path)
    if path.suffix == "":
        path = path.with_suffix(".zip")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle, zipfile.ZipFile(handle, "w") as archive:
            archive.writestr(
                METADATA, json.dumps({"format_version": FORMAT_VERSION, **metadata}, indent=2)
            )
            for name, state in states.items():
                buffer = io.BytesIO()
                torch.save(state, buffer)
                archive.writestr(f"{name}.pth", buffer.getvalue())
        # mkstemp creates the file 0600; give it the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_archive(
    path: str | os.PathLike, device: torch.device | str = "cpu"
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read an archive written by `save_archive`; tensors are mapped onto ``device``."""
    path = Path(path)
    if not path.exists() and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    if not path.exists():
        raise FileNotFoundError(f"no agent archive at {str(path)!r}")
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        if METADATA not in names:
            raise ValueError(f"{str(path)!r} is not a cot-gym agent archive (no {METADATA})")
        metadata = json.loads(archive.read(METADATA))
        version = metadata.get("format_version")
        if version != FORMAT_VERSION:
            raise ValueError(
                f"{str(path)!r} has archive format version {version!r}; this cot-gym reads "
                f"version {FORMAT_VERSION} only (save it again with a matching release)"
            )
        states = {
            name[: -len(".pth")]: torch.load(
                io.BytesIO(archive.read(name)), map_location=device, weights_only=True
            )
            for name in names
            if name.endswith(".pth")
        }
    return metadata, states

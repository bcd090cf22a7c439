"""Agent archives: one zip of JSON metadata and torch state files, written atomically."""

from __future__ import annotations

import glob
import io
import json
import os
import pickle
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
    interrupted save never leaves a truncated archive (nor destroys an earlier one); the
    temporary files a killed save of ``path`` left behind are deleted by the next save of
    ``path``. A path without a suffix gets ``.zip``, as in Stable-Baselines3.
    """
    path = Path(path)
    if path.suffix == "":
        path = path.with_suffix(".zip")
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        stale.unlink(missing_ok=True)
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
    """Read an archive written by `save_archive`; tensors are mapped onto ``device``.

    Raises:
        FileNotFoundError: If there is no file at ``path`` (nor at ``path.zip``).
        ValueError: If the file is not a readable archive of this format: not a zip, a
            truncated or corrupted zip, invalid JSON metadata, a corrupted weights file,
            or another format version; the message names the file and the part.
    """
    path = Path(path)
    if not path.exists() and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    if not path.exists():
        raise FileNotFoundError(f"no agent archive at {str(path)!r}")
    if not path.is_file():
        raise ValueError(f"an agent archive must be a .zip file, got the folder {str(path)!r}")
    damaged = "save the agent again, or use another checkpoint"
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            if METADATA not in names:
                if _first_entry(path) == METADATA:
                    # Cut short inside a weights file: zipfile found that file's own (torch
                    # zip) directory instead of the archive's.
                    raise zipfile.BadZipFile("the archive's directory is missing")
                raise ValueError(f"{str(path)!r} is not a cot-gym agent archive (no {METADATA})")
            metadata = _read_metadata(archive, path)
            states = {
                name[: -len(".pth")]: _read_state(archive, name, path, device)
                for name in names
                if name.endswith(".pth")
            }
    except zipfile.BadZipFile as err:  # truncated (no central directory) or a bad CRC
        raise ValueError(
            f"{str(path)!r} is not a readable agent archive: a truncated or corrupted zip "
            f"({err}); {damaged}"
        ) from None
    return metadata, states


def _first_entry(path: Path) -> str | None:
    """The name in the zip local header at the start of ``path`` (`save_archive` writes
    :data:`METADATA` first), or None."""
    with open(path, "rb") as handle:
        header = handle.read(30)
        if len(header) < 30 or header[:4] != b"PK\x03\x04":
            return None
        name_length = int.from_bytes(header[26:28], "little")
        return handle.read(name_length).decode("utf-8", "replace")


def _read_metadata(archive: zipfile.ZipFile, path: Path) -> dict[str, Any]:
    """The archive's metadata, with its format version checked."""
    try:
        metadata = json.loads(archive.read(METADATA))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(
            f"{str(path)!r}: {METADATA} must be valid JSON, got a parse error ({err}); the "
            "archive was edited or damaged"
        ) from None
    if not isinstance(metadata, dict):
        raise ValueError(
            f"{str(path)!r}: {METADATA} must be a JSON object, got a {type(metadata).__name__}"
        )
    version = metadata.get("format_version")
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{str(path)!r} has archive format version {version!r}; this cot-gym reads "
            f"version {FORMAT_VERSION} only (save it again with a matching release)"
        )
    return metadata


def _read_state(archive: zipfile.ZipFile, name: str, path: Path, device: torch.device | str) -> Any:
    """``torch.load`` of one state file, a damaged one reported as such."""
    data = archive.read(name)
    try:
        return torch.load(io.BytesIO(data), map_location=device, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as err:
        # torch's advice to pass weights_only=False does not apply: the file is damaged.
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        reason = next((x for x in lines if x.startswith("WeightsUnpickler error")), None)
        if reason is None:
            reason = lines[0] if lines and "weights_only" not in lines[0] else type(err).__name__
        raise ValueError(
            f"{str(path)!r}: the weights file {name} is corrupted and cannot be read "
            f"({reason}); save the agent again, or use another checkpoint"
        ) from None

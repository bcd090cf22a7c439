"""A dataset named by its Hugging Face Hub repo id (``lerobot/pusht``), found where LeRobot and
``huggingface_hub`` keep downloads on disk. Nothing is downloaded.

The places, in order (each environment variable read when looked up):

1. ``$HF_LEROBOT_HOME/<org>/<name>``: LeRobot's dataset root (``HF_LEROBOT_HOME`` defaults to
   ``$HF_HOME/lerobot``, ``HF_HOME`` to ``~/.cache/huggingface``).
2. ``$HF_LEROBOT_HOME/hub/datasets--<org>--<name>/snapshots/<revision>/``: the snapshot cache
   LeRobot downloads into when no ``root`` is given.
3. ``$HF_HUB_CACHE/datasets--<org>--<name>/snapshots/<revision>/`` (``HF_HUB_CACHE`` defaults to
   ``$HF_HOME/hub``): what ``huggingface_hub``'s ``snapshot_download`` and
   ``hf download --repo-type dataset`` write.

In a snapshot cache the revision is the commit ``refs/main`` names when that file exists, else
``refs/v3.0`` (then ``v2.1``, ``v2.0``: the codebase-version tags LeRobot downloads by), else the
one snapshot there (several and no such ref: each is listed, for the user to pass one as a
path).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from agents.datasets.lerobot import VERSIONS

#: ``org/name`` as the Hub spells repo ids: letters, digits, ``-``, ``_`` and ``.``.
_REPO_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[\w.-]*[A-Za-z0-9_]")
#: The refs a snapshot cache is read at, in order: the Hub's default branch, then LeRobot's
#: codebase-version tags, newest first.
REFS = ("main", *sorted(VERSIONS, reverse=True))


def is_repo_id(name: str) -> bool:
    """Whether ``name`` has the form of a Hub repo id, ``org/name``."""
    return len(name) <= 96 and _REPO_ID.fullmatch(name) is not None and ".." not in name


def hf_home() -> Path:
    """``$HF_HOME``, else ``$XDG_CACHE_HOME/huggingface``, else ``~/.cache/huggingface``."""
    if "HF_HOME" in os.environ:
        return Path(os.environ["HF_HOME"]).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(cache).expanduser() / "huggingface"


def lerobot_home() -> Path:
    """LeRobot's dataset root: ``$HF_LEROBOT_HOME``, else ``$HF_HOME/lerobot``."""
    if "HF_LEROBOT_HOME" in os.environ:
        return Path(os.environ["HF_LEROBOT_HOME"]).expanduser()
    return hf_home() / "lerobot"


def hub_cache() -> Path:
    """The Hugging Face hub cache: ``$HF_HUB_CACHE``, else ``$HF_HOME/hub``."""
    if "HF_HUB_CACHE" in os.environ:
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    return hf_home() / "hub"


def places(repo_id: str) -> list[Path]:
    """The folders where ``repo_id`` may be on disk, in lookup order (they need not exist);
    a snapshot cache stands for the revision chosen in it (see the module docstring).

    Raises:
        ValueError: If ``repo_id`` is not of the form ``org/name``, or a snapshot cache holds
            several snapshots and none of `REFS` (listing them).
    """
    if not is_repo_id(repo_id):
        raise ValueError(f"{repo_id!r} is not a Hub repo id of the form org/name")
    folder = "datasets--" + repo_id.replace("/", "--")
    caches = [lerobot_home() / "hub" / folder, hub_cache() / folder]
    return [lerobot_home() / repo_id, *(_snapshot(cache) for cache in caches)]


def _snapshot(cache: Path) -> Path:
    """``cache/snapshots/<revision>`` (the first of `REFS` there, else the only one): the
    folder to look in. Where there is none, ``cache/snapshots`` itself (which holds no
    dataset), to list."""
    snapshots = cache / "snapshots"
    for name in REFS:
        ref = cache / "refs" / name
        if ref.is_file():
            return snapshots / ref.read_text().strip()
    found = sorted(p for p in snapshots.iterdir() if p.is_dir()) if snapshots.is_dir() else []
    if len(found) > 1:
        raise ValueError(
            f"{cache}: {len(found)} snapshots ({', '.join(p.name for p in found)}) and no "
            f"refs ({', '.join(REFS)}) to choose one; pass the snapshot folder you mean as the "
            "dataset path"
        )
    return found[0] if found else snapshots


def not_found(repo_id: str) -> str:
    """The end of the message for a repo id found nowhere: ``nor a Hub dataset on this
    machine (the places looked; how to fetch it)``."""
    shown = [str(p) for p in places(repo_id)]
    return (
        f"nor a Hub dataset on this machine (looked in {', '.join(shown[:-1])} and {shown[-1]}; "
        f"nothing is downloaded: fetch it first with `hf download {repo_id} --repo-type "
        f"dataset` or LeRobot's LeRobotDataset({repo_id!r}), or pass its folder)"
    )

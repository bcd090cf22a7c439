"""The round trip ours -> LeRobot -> ours, measured for `benchmarks/datasets_io.py`
``--lerobot-python`` (and run by tests/datasets/test_lerobot_interop.py).

LeRobot pins its own torch, so its half runs in a separate Python (`_lerobot_side.py`, with
LeRobot 0.6.1 installed): ``LeRobotDataset(repo_id, root=...)`` reads every frame of one of
our exports, then LeRobot's own writer writes those frames as a new dataset, which our reader
reads back. Nothing here imports lerobot.

1. Exports push-T ``pixels_agent_pos`` expert demos (Minari) with ``cot-gym export-dataset``'s
   code, once with PNG frames and once with AV1 video, split over several data and video files.
2. For each: whether LeRobot's ``ds[i]["task"]`` is the task string, how far LeRobot's
   low-dim arrays are from the columns we wrote and its pixels from the demos' exact frames;
   then the same for our reader reading LeRobot's copy.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

#: The side script, run with LeRobot's Python.
SIDE = Path(__file__).with_name("_lerobot_side.py")
#: The export's camera and state features, by the demos' observation keys.
KEYS = {"observation.image": "pixels", "observation.state": "agent_pos"}
#: Frame parquet (and video) file sizes (MiB) small enough to split the export over files.
DATA_FILES_MIB, VIDEO_FILES_MIB = 0.02, 0.01


def lerobot_version(python: str) -> str:
    """The version of lerobot installed for ``python``.

    Raises:
        RuntimeError: If ``python`` does not run or has no lerobot.
    """
    query = "from importlib.metadata import version; print(version('lerobot'))"
    try:
        result = subprocess.run([python, "-c", query], capture_output=True, text=True)
    except OSError as error:
        raise RuntimeError(f"{python}: cannot run it as the LeRobot Python ({error})") from error
    if result.returncode != 0:
        raise RuntimeError(
            f"{python}: no lerobot installed there ({result.stderr.strip().splitlines()[-1:]}); "
            'install it with `pip install "lerobot[dataset,diffusion]==0.6.1"`'
        )
    return result.stdout.strip()


def through_lerobot(python: str, folder: Path, work: Path) -> tuple[dict[str, np.ndarray], Path]:
    """What LeRobot reads from ``folder`` (every frame, by key), and the folder LeRobot's
    writer made of it (under ``work``, with LeRobot's home there and the hub offline)."""
    dump, copy = work / "lerobot.npz", work / "lerobot-copy"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(work / "home")}
    subprocess.run([python, str(SIDE), str(folder), str(dump), str(copy)], check=True, env=env,
                   stdout=sys.stderr)  # fmt: skip
    with np.load(dump) as frames:
        return dict(frames), copy


def difference(got: np.ndarray, expected: np.ndarray) -> dict[str, Any]:
    """Whether ``got`` equals ``expected`` (same shape), its mean, 99th percentile and max
    absolute error, and whether the two are equal once rounded to float32 (LeRobot gives
    every float feature as float32, whatever ``info.json`` declares)."""
    got, expected = np.asarray(got), np.asarray(expected)
    if got.shape != expected.shape:
        raise ValueError(f"shapes differ: {got.shape} against {expected.shape}")
    error = np.abs(got.astype(np.float64) - expected.astype(np.float64))
    as_float32 = np.array_equal(got.astype(np.float32), expected.astype(np.float32))
    return {"exact": bool(np.array_equal(got, expected)), "equal_as_float32": bool(as_float32),
            "mean_abs": float(error.mean()), "p99_abs": float(np.percentile(error, 99)),
            "max_abs": float(error.max()),
            "dtypes": [str(got.dtype), str(expected.dtype)]}  # fmt: skip


def frame_columns(folder: Path) -> dict[str, np.ndarray]:
    """Every column of ``folder``'s frame parquet files but images, in frame order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.concat_tables(pq.read_table(f) for f in sorted(folder.glob("data/*/*.parquet")))
    return {name: np.stack(table[name].to_numpy(zero_copy_only=False))
            for name in table.column_names if not pa.types.is_struct(table[name].type)}  # fmt: skip


def compare(python: str, folder: Path, source: Any, work: Path) -> dict[str, Any]:
    """LeRobot reading ``folder`` (our export of ``source``, `agents.data.Demonstrations`),
    and our reader reading LeRobot's copy, against the arrays we wrote."""
    from agents.data import Demonstrations
    from agents.datasets import open_dataset

    keys = [f"{name}={key}" for name, key in KEYS.items()]
    tasks = open_dataset(folder, obs_keys=keys).reader.metadata["tasks"]
    start = time.perf_counter()
    frames, copy = through_lerobot(python, folder, work)
    seconds = time.perf_counter() - start
    ours = frame_columns(folder)
    pixels = source.observations["pixels"]
    read = {"task_is_string": bool(all(str(t) == tasks[0] for t in frames["task"])),
            "low_dim": {k: difference(frames[k], v) for k, v in ours.items() if k in frames},
            "pixels": difference(frames["observation.image"], pixels)}  # fmt: skip
    copied = open_dataset(copy, obs_keys=keys)
    back, copy_tasks = Demonstrations.from_dataset(copied), copied.reader.metadata["tasks"]
    low_dim = {"actions": difference(back.actions, source.actions),
               "agent_pos": difference(back.observations["agent_pos"],
                                       source.observations["agent_pos"])}  # fmt: skip
    low_dim |= {k: difference(v, ours[k]) for k, v in frame_columns(copy).items() if k in ours}
    return {
        "tasks": tasks,
        "lerobot_reads_ours": read,
        "ours_reads_lerobots_copy": {
            "tasks": copy_tasks, "task_is_string": copy_tasks == tasks,
            "episode_lengths_equal": bool(np.array_equal(back.episode_ends, source.episode_ends)),
            "low_dim": low_dim, "pixels": difference(back.observations["pixels"], pixels),
        },
        "lerobot_seconds": seconds,
        "files": {"data": len(list(folder.glob("data/*/*.parquet"))),
                  "video": len(list(folder.glob("videos/*/*/*.mp4")))},
    }  # fmt: skip


def measure(python: str, root: Path, episodes: int) -> dict[str, Any]:
    """The round trip of ``episodes`` push-T pixel demos (collected under ``root`` if they are
    not there), exported with PNG frames and with AV1 video."""
    from agents.data import Demonstrations
    from cot_gym.export_dataset import export_lerobot
    from cot_gym.train import ensure_dataset

    version = lerobot_version(python)
    obs = "pixels_agent_pos"
    minari = ensure_dataset("pusht", obs, f"cot_gym/pusht-{obs}-io{episodes}-v0", episodes,
                            root / "datasets", progress=False)  # fmt: skip
    source = Demonstrations.from_dataset(str(minari))
    codecs = {}
    for codec in ("png", "av1"):
        work = root / f"lerobot-roundtrip-{codec}"
        shutil.rmtree(work, ignore_errors=True)  # LeRobot's writer refuses an existing folder
        folder = export_lerobot(str(minari), work / "ours", codec=codec,
                                data_files_size_in_mb=DATA_FILES_MIB,
                                video_files_size_in_mb=VIDEO_FILES_MIB)  # fmt: skip
        codecs[codec] = compare(python, folder, source, work)
    info = json.loads((root / "lerobot-roundtrip-png" / "ours" / "meta/info.json").read_text())
    return {
        "lerobot_version": version, "minari": str(minari), "episodes": len(source.episode_ends),
        "frames": len(source.actions), "image_shape": list(source.observations["pixels"].shape[1:]),
        "fps": info["fps"], "data_files_size_in_mb": DATA_FILES_MIB,
        "video_files_size_in_mb": VIDEO_FILES_MIB, "codecs": codecs,
    }  # fmt: skip

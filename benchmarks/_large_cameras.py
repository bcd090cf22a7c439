"""Camera datasets larger than memory, measured for `benchmarks/datasets_io.py` ``--large``.

1. Writes a synthetic LeRobot v3.0 folder with our exporter
   (`agents.datasets.lerobot_writer.write_lerobot`, AV1): ``E`` episodes of ``T`` frames from
   ``C`` cameras of ``H x W`` (a drifting texture and a square that follows the state), a 2-D
   state and action; reused when it is there.
2. Trains the CPU image recipe (`cot_gym.tasks.PUSHT_PIXEL_CPU_RECIPE`, COT) at 96x96 after
   resizing (`agents.common.resize`), each run in a fresh process: frames in memory, then
   from a frame store (`agents.datasets.frame_store`) built in that run (its one-off cost),
   then from the store built before. Each run reports its peak resident set (``VmHWM``), the
   seconds to its first training step (reading, resizing, the store, COT's image PCA and
   K-means) and the median step time.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

#: The cameras' names in the folder (``observation.images.<name>``).
CAMERAS = ("top", "wrist", "left", "right")
#: The size frames are resized to for training.
TRAIN_SIZE = 96


def synthetic_episodes(
    episodes: int, frames: int, cameras: int, height: int, width: int, seed: int = 0
) -> Iterator[dict[str, Any]]:
    """Episodes of ``frames`` steps: ``cameras`` uint8 ``(frames, height, width, 3)`` views,
    ``state`` ``(frames, 2)`` (a random walk, pixels) and ``actions`` its steps."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:height, 0:width]
    side = max(min(height, width) // 8, 1)
    centre = np.array([height / 2, width / 2])
    for _ in range(episodes):
        state = centre + np.cumsum(rng.normal(0.0, 3.0, (frames, 2)), axis=0)
        views = {}
        for c, name in enumerate(CAMERAS[:cameras]):
            texture = ((cols * (c + 1) + rows) % 256).astype(np.uint8)
            video = np.empty((frames, height, width, 3), np.uint8)
            for t in range(frames):
                video[t, ..., 0] = texture
                video[t, ..., 1] = np.roll(texture, t, axis=1)
                video[t, ..., 2] = 40 * c
                y, x = int(state[t, 0]) % (height - side), int(state[t, 1]) % (width - side)
                video[t, y : y + side, x : x + side] = (255, 30, 30)
            views[name] = video
        actions = np.diff(state, axis=0, prepend=state[:1])
        yield {"observations": {**views, "state": state.astype(np.float32)},
               "actions": actions.astype(np.float32)}  # fmt: skip


def ensure_folder(root: Path, size: dict[str, int]) -> tuple[Path, dict[str, Any]]:
    """The synthetic folder of ``size`` (episodes, frames, cameras, height, width) under
    ``root``, written (and timed) when missing; its export record."""
    from agents.datasets.lerobot_writer import write_lerobot

    name = "large-{episodes}x{frames}-{cameras}cam-{height}x{width}".format(**size)
    folder, record_file = root / name, root / f"{name}.json"
    if folder.is_dir() and record_file.is_file():
        return folder, json.loads(record_file.read_text())
    start, cpu = time.perf_counter(), _cpu_seconds()
    write_lerobot(synthetic_episodes(**size), folder, fps=50, video_codec="av1", overwrite=True)
    record = {"seconds": time.perf_counter() - start, "cpu_seconds": _cpu_seconds() - cpu,
              "mib": sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) / 2**20,
              "raw_gib": size["episodes"] * size["frames"] * size["cameras"] * size["height"]
              * size["width"] * 3 / 2**30}  # fmt: skip
    record_file.write_text(json.dumps(record, indent=2) + "\n")
    return folder, record


def _cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (the encoder's threads too)."""
    own, children = (resource.getrusage(who) for who in
                     (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))  # fmt: skip
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def train_once(folder: str, mode: str, cache: str, steps: int) -> dict[str, Any]:
    """One training run in this process; ``mode``: ``memory`` or ``store`` (in ``cache``)."""
    import torch
    from _common import StepTimer, peak_rss_bytes

    from agents import CotAgent
    from agents.datasets import open_dataset
    from cot_gym.tasks import PUSHT_PIXEL_CPU_RECIPE

    torch.set_num_threads(1)
    recipe = json.loads(json.dumps(dict(PUSHT_PIXEL_CPU_RECIPE)))
    store = cache if mode == "store" else False
    agent = CotAgent("CnnUnetPolicy", **recipe, seed=0, device="cpu", verbose=0,
                     image_size=TRAIN_SIZE, frame_store=store)  # fmt: skip
    timer = StepTimer()
    start = time.perf_counter()
    agent.learn(open_dataset(folder), steps, callback=timer, progress_bar=False)
    times = np.diff([start, *timer.stamps])
    return {"mode": mode, "to_first_step_s": float(times[0]),
            "step_s_median": float(np.median(times[len(times) // 5 + 1 :])),
            "steps": steps, "peak_rss_mib": peak_rss_bytes() / 2**20,
            "obs_shapes": {k: list(v) for k, v in agent.obs_shapes.items()}}  # fmt: skip


def measure(root: Path, size: dict[str, int], steps: int) -> dict[str, Any]:
    """The export, then the three training runs (each in a fresh process)."""
    folder, export = ensure_folder(root, size)
    cache = root / "frame-cache"
    for stale in cache.glob("*"):  # the cold run builds the store from nothing
        stale.unlink()
    runs = {}
    for label, mode in [("in memory", "memory"), ("frame store, built in this run", "store"),
                        ("frame store, reused", "store")]:  # fmt: skip
        line = subprocess.run(
            [sys.executable, __file__, str(folder), mode, str(cache), str(steps)],
            check=True, capture_output=True, text=True,
        ).stdout.strip().splitlines()[-1]  # fmt: skip
        runs[label] = json.loads(line)
    store_mib = sum(f.stat().st_size for f in cache.glob("*.npy")) / 2**20
    return {"size": size, "folder": str(folder), "export": export, "runs": runs,
            "store_mib": store_mib, "train_size": TRAIN_SIZE}  # fmt: skip


if __name__ == "__main__":
    print(json.dumps(train_once(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]))))

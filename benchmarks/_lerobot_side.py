"""The LeRobot half of the round trip ours -> LeRobot -> ours (`benchmarks/_lerobot_roundtrip.py`,
used by `benchmarks/datasets_io.py --lerobot-python` and tests/datasets/test_lerobot_interop.py),
run with LeRobot 0.6.1's own Python (``$LEROBOT_PYTHON``; it imports lerobot, never cot-gym).

``python _lerobot_side.py SRC DUMP DST``: open the folder SRC with ``LeRobotDataset``, save every
frame as LeRobot gives it (``ds[i]``: cameras back to ``(H, W, C)`` uint8, the ``task`` strings)
to the ``.npz`` file DUMP, then write those frames as a new dataset DST with LeRobot's own
writer (``LeRobotDataset.create``, ``add_frame``, ``save_episode``, ``finalize``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import DEFAULT_FEATURES


def read(src: Path) -> tuple[LeRobotDataset, dict[str, np.ndarray]]:
    """Every frame of ``src`` through ``LeRobotDataset.__getitem__``, stacked by key."""
    dataset = LeRobotDataset("local/export", root=src, video_backend="pyav")
    cameras = set(dataset.meta.camera_keys)
    columns: dict[str, list] = {}
    for i in range(len(dataset)):
        for key, value in dataset[i].items():
            if key in cameras:  # (C, H, W) float in [0, 1] -> the stored pixels
                value = np.rint(value.numpy() * 255).astype(np.uint8).transpose(1, 2, 0)
            elif key != "task":
                value = value.numpy()
            columns.setdefault(key, []).append(value)
    return dataset, {key: np.stack(values) for key, values in columns.items()}


def write(dataset: LeRobotDataset, frames: dict[str, np.ndarray], dst: Path) -> None:
    """``frames`` as a new dataset at ``dst``, episode by episode, with LeRobot's writer."""
    meta = dataset.meta
    features = {k: v for k, v in meta.features.items() if k not in DEFAULT_FEATURES}
    out = LeRobotDataset.create("local/roundtrip", fps=meta.fps, features=features, root=dst,
                                use_videos=bool(meta.video_keys))  # fmt: skip
    for episode in range(meta.total_episodes):
        row = meta.episodes[episode]
        for i in range(row["dataset_from_index"], row["dataset_to_index"]):
            frame = {"task": str(frames["task"][i])}
            for key, spec in features.items():
                value = frames[key][i]
                if spec["dtype"] not in ("image", "video"):
                    value = np.asarray(value, spec["dtype"]).reshape(spec["shape"])
                frame[key] = value
            out.add_frame(frame)
        out.save_episode()
    out.finalize()


def main(src: str, dump: str, dst: str) -> None:
    dataset, frames = read(Path(src))
    np.savez(dump, **frames)
    write(dataset, frames, Path(dst))


if __name__ == "__main__":
    main(*sys.argv[1:])

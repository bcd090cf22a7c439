"""LeRobot 0.6.1's own code opens our exports, and ours -> LeRobot -> ours keeps the arrays.

Needs a separate Python with LeRobot (it pins its own torch), named by ``LEROBOT_PYTHON``:

    python3.12 -m venv /tmp/lerobot-venv
    /tmp/lerobot-venv/bin/pip install "lerobot[dataset,diffusion]==0.6.1"
    export LEROBOT_PYTHON=/tmp/lerobot-venv/bin/python
    pytest -m slow -n0 tests/datasets/test_lerobot_interop.py

LeRobot's half runs in that Python (`benchmarks/_lerobot_side.py`, which
`benchmarks/datasets_io.py --lerobot-python` runs too): ``LeRobotDataset(repo_id, root=...)``
reads every frame of our export, then LeRobot's writer writes them as a new dataset, which our
reader reads back.
"""

import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from lerobot_features import load_frames
from test_lerobot_export import KEYS, TASK, concat, demos

from agents.datasets import open_dataset
from agents.datasets.lerobot_writer import write_lerobot
from benchmarks._lerobot_roundtrip import through_lerobot

LEROBOT_PYTHON = os.environ.get("LEROBOT_PYTHON")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not LEROBOT_PYTHON, reason="LEROBOT_PYTHON names no Python with lerobot"),
]
#: Mean absolute pixel error (0..255) of one AV1 encode at LeRobot's crf 30, and of two.
AV1_ERROR, AV1_TWICE_ERROR = 4.0, 6.0


def pixel_error(got: np.ndarray, expected: np.ndarray) -> float:
    assert got.shape == expected.shape and got.dtype == np.uint8
    return float(np.abs(got.astype(int) - expected).mean())


def schema(file: Path) -> dict[str, str]:
    return {field.name: str(field.type) for field in pq.read_schema(file)}


@pytest.mark.parametrize("codec", [None, "av1"])
def test_lerobot_opens_our_export_and_writes_what_we_read(tmp_path: Path, codec) -> None:
    eps = demos([30, 36, 32, 28], size=32)
    folder = write_lerobot(eps, tmp_path / "ours", fps=10, task=TASK, video_codec=codec,
                           data_files_size_in_mb=0.004, video_files_size_in_mb=0.003,
                           chunks_size=2)  # fmt: skip
    # Several files for LeRobot to follow by the episode index's chunk and file indices.
    assert len(list(folder.glob("data/*/*.parquet"))) > 2
    assert codec is None or len(list(folder.glob("videos/*/*/*.mp4"))) > 1
    frames, copy = through_lerobot(LEROBOT_PYTHON, folder, tmp_path)
    assert set(frames["task"]) == {TASK}
    np.testing.assert_array_equal(frames["action"], concat(eps, "actions"))
    np.testing.assert_array_equal(frames["observation.agent_pos"], concat(eps, "agent_pos"))
    np.testing.assert_array_equal(frames["observation.gripper"], concat(eps, "gripper")[:, 0])
    np.testing.assert_allclose(frames["next.reward"], concat(eps, "rewards"), rtol=1e-6)
    np.testing.assert_array_equal(frames["next.done"], concat(eps, "terminations"))
    pixels = concat(eps, "pixels")
    if codec is None:
        np.testing.assert_array_equal(frames["observation.image"], pixels)
    else:
        assert pixel_error(frames["observation.image"], pixels) < AV1_ERROR

    # LeRobot's writer lays its copy out as ours: the same episode-index and frame columns.
    index = "meta/episodes/chunk-000/file-000.parquet"
    assert schema(copy / index) == schema(folder / index)
    data = "data/chunk-000/file-000.parquet"
    assert schema(copy / data) == schema(folder / data)
    assert len(load_frames(copy, tmp_path / "hf")) == len(frames["action"])

    source = open_dataset(copy, obs_keys=KEYS)  # LeRobot's writer -> our reader
    assert source.reader.metadata["tasks"] == [TASK]
    back = list(source.iter_episodes())
    assert [len(e["actions"]) for e in back] == [len(e["actions"]) for e in eps]
    np.testing.assert_array_equal(np.concatenate([e["actions"] for e in back]), frames["action"])
    for key in ("agent_pos", "gripper"):
        np.testing.assert_array_equal(np.concatenate([e["observations"][key] for e in back]),
                                      concat(eps, key))  # fmt: skip
    images = np.concatenate([e["observations"]["pixels"] for e in back])
    if codec is None:
        np.testing.assert_array_equal(images, pixels)
    else:  # encoded by us, decoded and encoded again by LeRobot
        assert pixel_error(images, pixels) < AV1_TWICE_ERROR

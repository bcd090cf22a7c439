"""``benchmarks/datasets_io.py --large``'s measurement on a tiny synthetic set: the exporter's
folder, the three training runs at 96x96 (in memory, building the store, reusing it), and a
report that keeps the earlier run's tables; the ``--lerobot-python`` section without LeRobot."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
SIZE = {"episodes": 2, "frames": 24, "cameras": 2, "height": 100, "width": 120}


def test_large_cameras_measures_memory_and_the_store(tmp_path: Path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    monkeypatch.delitem(sys.modules, "_large_cameras", raising=False)
    import _large_cameras
    import datasets_io

    large = _large_cameras.measure(tmp_path, SIZE, steps=3)
    runs = large["runs"]
    assert list(runs) == ["in memory", "frame store, built in this run", "frame store, reused"]
    for run in runs.values():
        assert run["obs_shapes"]["images/top"] == [96, 96, 3]
        assert run["peak_rss_mib"] > 0 and run["step_s_median"] > 0
    assert large["export"]["raw_gib"] == 2 * 24 * 2 * 100 * 120 * 3 / 2**30
    # Two cameras of 48 frames at 96x96, and the header of each .npy file.
    assert 2 * 48 * 96 * 96 * 3 / 2**20 < large["store_mib"] < 2 * 48 * 96 * 96 * 3 / 2**20 + 0.01
    # A second measurement reuses the folder written by the first.
    stamp = (tmp_path / "large-2x24-2cam-100x120").stat().st_mtime_ns
    _large_cameras.ensure_folder(tmp_path, SIZE)
    assert (tmp_path / "large-2x24-2cam-100x120").stat().st_mtime_ns == stamp

    record = json.loads((ROOT / "docs" / "results" / "datasets.json").read_text())
    large.update(date="today", note="quiet", folder="runs/x")
    large["export"]["encoder"] = "libsvtav1"
    record.update(large_cameras=large, large_command="python benchmarks/datasets_io.py --large")
    text = datasets_io.report(record)
    for title in ("## Reading the frames", "## Training on the LeRobot folder",
                  "## Camera datasets larger than memory"):  # fmt: skip
        assert title in text
    assert "| frame store, reused |" in text and "2 episodes x 24 frames x 2 cameras" in text


def test_the_lerobot_round_trip_section_without_lerobot(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import _lerobot_roundtrip
    import datasets_io

    # This Python has no lerobot (it must not): the measurement refuses it, saying so.
    with pytest.raises(RuntimeError, match="no lerobot installed"):
        _lerobot_roundtrip.lerobot_version(sys.executable)
    with pytest.raises(RuntimeError, match="cannot run it"):
        _lerobot_roundtrip.lerobot_version("/nonexistent/python")
    got = _lerobot_roundtrip.difference(np.float32([1.5, 2.1]), np.float64([1.5, 2.1]))
    assert not got["exact"] and got["equal_as_float32"] and 0 < got["max_abs"] < 1e-6

    record = json.loads((ROOT / "docs" / "results" / "datasets.json").read_text())
    text = datasets_io.report(record)
    assert "## The LeRobot round trip: ours -> LeRobot 0.6.1 -> ours" in text
    assert "| PNG | ours, LeRobot's copy | the task string |" in text
    for key in ("lerobot_roundtrip", "lerobot_command"):
        record.pop(key)
    text = datasets_io.report(record)  # a report of no round trip says how to measure it
    assert datasets_io.LEROBOT_SKIPPED in text and "## Training on the LeRobot folder" in text

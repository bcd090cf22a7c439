"""A benchmark's cached run recorded before a setting existed is still its run (the new
setting had its default then), and a run of other settings is still refused."""

import json
from dataclasses import asdict

import pytest
from benchmark_test_utils import ROOT

from cot_gym.train import TrainSettings


def cached_run(tmp_path, settings: dict) -> tuple:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    dataset = tmp_path / "demos"
    (run_dir / "train.json").write_text(json.dumps({"settings": settings, "dataset": str(dataset)}))
    (run_dir / "model.zip").write_bytes(b"trained")
    return run_dir, dataset


def test_a_record_older_than_a_setting_is_the_same_run_and_other_settings_are_refused(
    tmp_path, monkeypatch
):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from _runs import train_run

    settings = TrainSettings(task="mw-push", obs_mode="state", steps=20)
    older = {k: v for k, v in asdict(settings).items() if k != "precision"}
    run_dir, dataset = cached_run(tmp_path, older)
    assert train_run(settings, dataset, run_dir) is None  # cached: nothing trained

    other = TrainSettings(task="mw-push", obs_mode="state", steps=21)
    with pytest.raises(SystemExit, match="other settings"):
        train_run(other, dataset, run_dir)

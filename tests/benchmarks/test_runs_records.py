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


def test_the_prefix_weighting_of_a_run_without_a_prefix_does_not_tell_runs_apart(
    tmp_path, monkeypatch
):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from _runs import train_run

    # Recorded when "uniform" was the default: without a prefix the weighting does nothing.
    settings = TrainSettings(task="mw-push", obs_mode="state", steps=20)
    run_dir, dataset = cached_run(tmp_path, {**asdict(settings), "prefix_weighting": "uniform"})
    assert settings.prefix_weighting == "balanced"
    assert train_run(settings, dataset, run_dir) is None
    # With a prefix it decides the loss: a run of the other weighting is another run.
    prefixed = {**asdict(settings), "prefix_rows": 9, "prefix_weighting": "uniform"}
    (run_dir / "train.json").write_text(json.dumps({"settings": prefixed, "dataset": str(dataset)}))
    with pytest.raises(SystemExit, match="other settings"):
        train_run(TrainSettings(task="mw-push", obs_mode="state", steps=20, prefix_rows=9),
                  dataset, run_dir)  # fmt: skip

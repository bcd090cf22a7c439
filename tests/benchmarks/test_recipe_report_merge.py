"""A learning-curve report keeps the committed curve of a run whose folder is gone, and a
rerun of the same run that reproduces it exactly keeps the committed points beyond it."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def report():
    spec = importlib.util.spec_from_file_location(
        "recipe_report", ROOT / "benchmarks" / "_recipe_report.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run(steps, coverage=lambda step: [step / 10, 0.5], **config):
    settings = {"name": "cnn", "method": "cot", "seed": 0, "lr": 5e-4, "steps": 50, **config}
    points = [
        {"step": s, "train_cpu_s": 7.0 * s, "midpoint-2": {"episode_coverage": coverage(s)}}
        for s in steps
    ]
    return {"config": settings, "points": points}


def merged(report, tmp_path, local, committed):
    path = tmp_path / "committed.json"
    path.write_text(json.dumps({"runs": committed}))
    return report.merge_committed(local, path)


def test_a_rerun_that_reproduces_the_committed_run_keeps_its_later_points(report, tmp_path):
    # Machine facts and when a call stopped differ; what is trained and its results do not.
    local = run([10, 20], machine="other", stop_at=20)
    (out,) = merged(report, tmp_path, [local], [run([10, 20, 30, 40], machine="first")])
    assert [p["step"] for p in out["points"]] == [10, 20, 30, 40]
    assert out["reproduced_to"] == 20 and out["config"]["machine"] == "other"


def test_a_run_of_other_settings_replaces_the_committed_one(report, tmp_path):
    local = run([10, 20], lr=1e-3)
    (out,) = merged(report, tmp_path, [local], [run([10, 20, 30, 40])])
    assert out["points"] == local["points"] and "reproduced_to" not in out


@pytest.mark.parametrize(
    "local",
    [
        run([10, 20], coverage=lambda step: [step / 10, 0.25]),  # other results
        run([10, 15]),  # a step the committed run did not evaluate
    ],
    ids=["results", "steps"],
)
def test_a_rerun_that_does_not_reproduce_keeps_the_committed_one_as_an_earlier_run(
    report, tmp_path, local
):
    # Same settings, other numbers (another machine): both runs are evidence, neither wins.
    committed = run([10, 20, 30, 40], date="2026-12-20 12:09 UTC")
    out, earlier = merged(report, tmp_path, [local], [committed])
    assert out["points"] == local["points"] and "reproduced_to" not in out
    assert earlier["points"] == committed["points"] and earlier["earlier_run"]
    assert earlier["config"]["name"] == "cnn, earlier run (2026-12-20)"
    # A later report reads both back from its own JSON: the earlier run is not replaced.
    again = merged(report, tmp_path, [local], [earlier, out])
    assert [r["config"]["name"] for r in again] == ["cnn", "cnn, earlier run (2026-12-20)"]


def test_a_committed_run_without_its_folder_is_kept(report, tmp_path):
    other = run([10], method="cfm")
    out = merged(report, tmp_path, [run([10])], [other])
    assert [r["config"]["method"] for r in out] == ["cfm", "cot"]


def test_a_run_reported_while_it_trains_is_extended_not_kept_twice(report, tmp_path):
    # The committed report saw the first points; the run has trained on since.
    local = run([10, 20, 30])
    (out,) = merged(report, tmp_path, [local], [run([10])])
    assert out["points"] == local["points"] and "reproduced_to" not in out

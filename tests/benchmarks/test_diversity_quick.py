"""The diversity benchmark's quick mode: every row and file, shares that add up, its cache.

Quick mode trains CFM, OT-CFM and COT on a few maze demos and tiny push-T agents of every
method (through ``benchmarks/pusht_recipe.py run``), evaluates each at its three samplers,
and writes ``diversity_quick.{md,json,png}``; a rerun must train and evaluate nothing.
"""

import json
from pathlib import Path

import pytest
from benchmark_test_utils import ROOT, run_script

SCRIPT = "diversity.py"
FLOWS = ("euler-1", "midpoint-2", "midpoint-4")
DP = ("ddim-2", "ddim-4", "ddim-10")


def quick(out: Path, results: Path) -> str:
    return run_script(SCRIPT, "--quick", "--out", str(out), "--results", str(results)).stdout


def test_quick_mode_writes_every_row_and_a_rerun_reuses_the_cache(tmp_path):
    runs, results_dir = tmp_path / "runs", tmp_path / "results"
    quick(runs, results_dir)

    results = json.loads((results_dir / "diversity_quick.json").read_text())
    assert results["config"]["quick"]
    maze, pusht = results["maze"], results["pusht"]
    flows = [f"{m} {s}" for m in ("CFM", "OT-CFM", "COT") for s in FLOWS]
    assert list(maze["rows"]) == flows
    assert list(pusht["rows"]) == flows + [f"DP {s}" for s in DP]
    assert len(pusht["eval_seeds"]) == 3 and min(pusht["eval_seeds"]) >= 100_000
    for part, names in ((maze, ("west", "east", "neither")), (pusht, ("ccw", "cw", "neither"))):
        for label, row in part["rows"].items():
            assert tuple(row["shares"]) == names, label
            assert sum(row["shares"].values()) == pytest.approx(1.0), label
            assert row["trajectory_variance"] > 0 and 0.0 <= row["success"] <= 1.0, label
            assert len(row["episode_label"]) == row["n_episodes"], label
    assert sum(maze["demos"]["shares"].values()) == pytest.approx(1.0)
    (demos,) = pusht["demos"].values()
    assert demos["large_error"] > 0 and sum(demos["shares"].values()) == pytest.approx(1.0)
    for row in pusht["rows"].values():
        assert 0.0 <= row["mean_max_coverage"] <= 1.0
        assert len(row["episode_net_rotation_deg"]) == row["n_episodes"]

    md = (results_dir / "diversity_quick.md").read_text()
    assert md.startswith("# Diversity") and "Quick mode" in md
    assert "Trajectory variance at Euler NFE 1 on the maze: COT" in md
    assert "| COT | euler-1 |" in md and "| DP | ddim-10 |" in md
    assert (results_dir / "diversity_quick.png").stat().st_size > 1000

    # A rerun trains and evaluates nothing: the same model files, the same numbers.
    models = {p: p.stat().st_mtime_ns for p in runs.rglob("model.zip")}
    assert len(models) == 3 + 4
    stdout = quick(runs, results_dir)
    assert not [line for line in stdout.splitlines() if line.startswith(("trained", "evaluated"))]
    assert sum(line.startswith("cached agent") for line in stdout.splitlines()) == 7
    assert {p: p.stat().st_mtime_ns for p in runs.rglob("model.zip")} == models
    again = json.loads((results_dir / "diversity_quick.json").read_text())
    assert again["maze"]["rows"] == maze["rows"] and again["pusht"]["rows"] == pusht["rows"]


def test_pusht_runs_without_models_is_skipped_with_a_message(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from diversity import pusht_part

    (tmp_path / "cot-s0").mkdir()
    (tmp_path / "cot-s0" / "config.json").write_text("{}")
    why = pusht_part(tmp_path, 2, tmp_path / "out", trace=False)["skipped"]
    assert "cot-s0" in why and "still training" in why and "--pusht-runs" in why
    why = pusht_part(tmp_path / "nowhere", 2, tmp_path / "out", trace=False)["skipped"]
    assert "is not a folder" in why

"""The success-vs-NFE benchmark's quick mode: every cell, the asked NFE grid, and its cache.

Quick mode runs push-T and PointMaze Medium (3 demos, 20 steps, 2 evaluation episodes of at
most 40 env steps) with the full sampler grid; the rerun after deleting one evaluation record
must redo that one evaluation only, with the same numbers, and retrain nothing.
"""

import json
from pathlib import Path

from benchmark_test_utils import ROOT, run_script

SCRIPT = "success_vs_nfe.py"
TASKS = ("pusht", "pointmaze-medium")
FLOW_GRID = {("euler", 1), ("euler", 2), ("midpoint", 2), ("midpoint", 4), ("midpoint", 10)}
DP_GRID = {("ddim", n) for n in (2, 4, 10, 20, 100)}
NAMES = {"cfm": "CFM", "ot": "OT-CFM", "cot": "COT", "dp": "DP"}


def quick(out: Path, *extra: str) -> str:
    return run_script(SCRIPT, "--quick", "--out", str(out), *extra).stdout


def test_quick_mode_fills_every_cell_and_reruns_only_what_is_missing(tmp_path):
    docs_md = ROOT / "docs" / "results" / "success_vs_nfe.md"
    docs_before = docs_md.stat().st_mtime_ns if docs_md.exists() else None
    runs = tmp_path / "runs"
    quick(runs, "--jobs", "2")

    results_dir = runs / "results"  # quick mode's default, not docs/results
    results = json.loads((results_dir / "success_vs_nfe.json").read_text())
    assert set(results["tasks"]) == set(TASKS)
    md = (results_dir / "success_vs_nfe.md").read_text()
    for task in TASKS:
        t = results["tasks"][task]
        section = md.split(f"## {task} (")[1].split("\n## ")[0]
        assert list(t["methods"]) == list(NAMES)
        assert any("quick mode" in note for note in t["notes"])
        for method, row in t["methods"].items():
            record = json.loads((runs / task / f"{method}-s0" / "evals.json").read_text())
            grid = DP_GRID if method == "dp" else FLOW_GRID
            assert {(e["solver"], e["nfe"]) for e in record["evals"].values()} == grid
            assert all(e["n_episodes"] == 2 for e in record["evals"].values())
            assert all(max(e["episode_length"]) <= 40 for e in record["evals"].values())
            assert record["demos"] >= 1 and record["steps"] == 20
            for label, cell in row["samplers"].items():
                assert cell["success"] is not None and cell["score"] is not None, (task, label)
                assert 0.0 <= cell["success"]["mean"] <= 1.0
            # One row in each of the success, score, trajectory-variance and length tables.
            assert section.count(f"| {NAMES[method]} |") == 4
        assert (results_dir / f"success_vs_nfe_{task}.png").stat().st_size > 1000
        verdicts = t["verdicts"]
        assert verdicts["cot_nfe2_vs_dp_ddim20"] and verdicts["cot_nfe2_vs_cfm_nfe4"]
        assert set(verdicts["ot_vs_cot"]) == {f"{s}-{n}" for s, n in FLOW_GRID}
        assert f"### {task}" in md
    assert "COT at NFE 2 (midpoint) matches DP at DDIM 20: **" in md
    assert "Not the full benchmark" in md

    # Drop one evaluation record: the rerun must redo exactly that one and retrain nothing.
    models = {p: p.stat().st_mtime_ns for p in runs.glob("*/*/model.zip")}
    assert len(models) == 8
    path = runs / "pusht" / "cot-s0" / "evals.json"
    before = json.loads(path.read_text())
    dropped = before["evals"].pop("midpoint-2")
    path.write_text(json.dumps(before))
    others = {p: json.loads(p.read_text()) for p in runs.glob("*/*/evals.json") if p != path}

    stdout = quick(runs)
    work = [line for line in stdout.splitlines() if line.startswith(("evaluated", "trained"))]
    assert len(work) == 1 and work[0].startswith("evaluated pusht cot-s0 midpoint-2:"), work
    assert {p: p.stat().st_mtime_ns for p in runs.glob("*/*/model.zip")} == models
    assert all(json.loads(p.read_text()) == record for p, record in others.items())
    redone = json.loads(path.read_text())["evals"]["midpoint-2"]
    for key in ("episode_success", "episode_score", "episode_length"):
        assert redone[key] == dropped[key]  # the saved agent and its noise stream repeat
    assert (docs_md.stat().st_mtime_ns if docs_md.exists() else None) == docs_before


def test_pixel_push_t_trains_the_image_network_and_fills_its_grid(tmp_path):
    """push-T on pixels runs the same pipeline: camera frames plus the agent position into
    `CnnUnetPolicy` (COT's conditions from the image PCA), every sampler recorded. (DP on
    pixels is the same code path but for the agent class; it is left out for CI time.)"""
    runs = tmp_path / "runs"
    quick(runs, "--tasks", "pusht-pixels", "--methods", "cot", "--eval-episodes", "1")

    results = json.loads((runs / "results" / "success_vs_nfe.json").read_text())
    t = results["tasks"]["pusht-pixels"]
    assert t["obs_mode"] == "pixels_agent_pos" and list(t["methods"]) == ["cot"]
    assert t["agent"]["policy"] == "CnnUnetPolicy" and t["agent"]["batch_size"] == 4
    record = json.loads((runs / "pusht-pixels" / "cot-s0" / "evals.json").read_text())
    assert {(e["solver"], e["nfe"]) for e in record["evals"].values()} == FLOW_GRID
    assert record["steps"] == 4 and record["task"] == "pusht-pixels"
    assert all(e["score_name"] == "mean max coverage" for e in record["evals"].values())
    md = (runs / "results" / "success_vs_nfe.md").read_text()
    assert "## pusht-pixels (pixels_agent_pos observations)" in md

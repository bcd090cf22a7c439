"""The clusters benchmark's quick mode: its outputs, the K sweep's two end points, its cache.

Quick mode (3 demos, 20 steps, 2 evaluation episodes, 3 coupling batches) on push-T: every
run of the sweep is trained, evaluated and reported; K = 1 must pair every target exactly
as OT does, K = |D| must give every training window its own condition and pair (almost)
every target with the noise that drew its condition, so its pairs are as long as
independent ones; a rerun must redo nothing.
"""

import json
from pathlib import Path

import pytest
from benchmark_test_utils import ROOT, run_script

SCRIPT = "clusters.py"
RUNS = ["cfm", "ot", "cot-k1", "cot-k8", "cot-k16", "cot-k64", "cot-k256", "cot-kD",
        "cot-k64-g0.01x", "cot-k64-g0.03x", "cot-k64-g0.1x"]  # fmt: skip


def quick(out: Path) -> str:
    return run_script(SCRIPT, "--quick", "--tasks", "pusht", "--out", str(out), timeout=600).stdout


def test_quick_mode_runs_the_sweep_and_its_end_points_are_ot_and_cfm(tmp_path):
    docs_md = ROOT / "docs" / "results" / "clusters.md"
    docs_before = docs_md.stat().st_mtime_ns if docs_md.exists() else None
    runs = tmp_path / "runs"
    quick(runs)

    results_dir = runs / "results"  # quick mode's default, not docs/results
    t = json.loads((results_dir / "clusters.json").read_text())["tasks"]["pusht"]
    assert list(t["runs"]) == RUNS
    assert any("quick mode" in note for note in t["notes"])
    md = (results_dir / "clusters.md").read_text()
    assert all(f"| {name} |" in md for name in RUNS)
    assert (results_dir / "clusters.png").stat().st_size > 1000
    for name, row in t["runs"].items():
        assert set(row["samplers"]) == {"euler-1", "midpoint-2"}, name
        assert all(c["n_episodes"] == 2 for c in row["samplers"].values())
        assert 0.0 <= row["samplers"]["euler-1"]["score"] <= 1.0
    rows = t["runs"]
    assert rows["cfm"]["pair_cost_ratio"] == 1.0
    assert rows["ot"]["ot_agreement"] == 1.0 and rows["ot"]["pair_cost_ratio"] < 0.9

    # K = 1: one condition, so the adaptive gamma is 0 and COT is OT on every batch.
    k1 = rows["cot-k1"]
    assert k1["n_clusters_realised"] == 1 and k1["gamma_used"]["mean"] == 0.0
    assert k1["ot_agreement"] == 1.0
    assert k1["pair_cost_ratio"] == pytest.approx(rows["ot"]["pair_cost_ratio"], rel=1e-12)

    # K = |D|: n_clusters is the number of windows and each window is its own condition;
    # targets then (nearly all) get the noise that drew their own condition: CFM's pairs.
    kd = rows["cot-kD"]
    assert kd["n_clusters_is_windows"] and kd["n_clusters"] == t["n_windows"]
    assert kd["n_clusters_realised"] == t["n_windows"]
    assert kd["own_condition_share"] >= 0.85
    assert kd["pair_cost_ratio"] == pytest.approx(1.0, abs=0.03)
    assert k1["pair_cost_ratio"] < rows["cot-k64"]["pair_cost_ratio"] < kd["pair_cost_ratio"]

    # The fixed gammas are the stated multiples of the adaptive one at K = 64, and trained so.
    adaptive = rows["cot-k64"]["gamma_used"]["mean"]
    for factor in (0.01, 0.03, 0.1):
        name = f"cot-k64-g{factor:g}x"
        assert rows[name]["gamma"] == float(f"{factor * adaptive:.2g}")
        record = json.loads((runs / "pusht" / f"{name}-s0" / "evals.json").read_text())
        assert record["agent"]["gamma"] == rows[name]["gamma"]
        train = json.loads((runs / "pusht" / f"{name}-s0" / "train.json").read_text())
        assert train["agent_kwargs"] == {"gamma": rows[name]["gamma"]}

    # A rerun finds everything cached: no coupling measured, nothing trained or evaluated.
    models = {p: p.stat().st_mtime_ns for p in runs.glob("pusht/*/model.zip")}
    assert len(models) == len(RUNS)
    stdout = quick(runs)
    assert not [s for s in stdout.splitlines() if s.startswith(("coupling", "trained", "eval"))]
    assert {p: p.stat().st_mtime_ns for p in runs.glob("pusht/*/model.zip")} == models
    assert (docs_md.stat().st_mtime_ns if docs_md.exists() else None) == docs_before

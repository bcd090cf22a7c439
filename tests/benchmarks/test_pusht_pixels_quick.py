"""benchmarks/pusht_pixels.py end to end at toy size: a pixel run, the conditions diagnostic
and the report regenerated from what the run folder holds."""

import json

from benchmark_test_utils import run_script

SCRIPT = "pusht_pixels.py"
TINY_NET = {
    "preset": "tiny",
    "obs_encoder_kwargs": {
        "backbone": "small-cnn", "backbone_kwargs": {"widths": [16, 32], "num_keypoints": 4},
    },
}  # fmt: skip
TINY = [
    "--name", "tiny", "--episodes", "3", "--pool", "3", "--steps", "20", "--eval-every", "10",
    "--eval-episodes", "2", "--episode-steps", "20", "--batch-size", "8", "--n-clusters", "4",
    "--policy-kwargs", json.dumps(TINY_NET),
]  # fmt: skip


def test_run_conditions_and_report(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    run_script(SCRIPT, "run", *TINY, "--out", str(runs), timeout=600)
    config = json.loads((runs / "tiny" / "cot-s0" / "config.json").read_text())
    # The recipe's defaults, the caller's options over them.
    assert (config["obs"], config["policy"], config["n_action_steps"]) == (
        "pixels_agent_pos", "CnnUnetPolicy", 2,
    )  # fmt: skip
    assert (config["steps"], config["batch_size"]) == (20, 8)
    curve = [json.loads(line) for line in (runs / "tiny" / "cot-s0" / "curve.jsonl").open()]
    assert [p["step"] for p in curve] == [10, 20]

    # A lever's short run: batches drawn 4 rows per cluster.
    lever = [*TINY, "--name", "lever-m4", "--steps", "10", "--rows-per-cluster", "4"]
    run_script(SCRIPT, "run", *lever, "--out", str(runs), timeout=600)
    lever_config = json.loads((runs / "lever-m4" / "cot-s0" / "config.json").read_text())
    assert lever_config["rows_per_cluster"] == 4
    run_script(SCRIPT, "straightness", "--episodes", "1", "--windows", "6", "--out", str(runs),
               timeout=600)  # fmt: skip
    measured = json.loads((runs / "tiny" / "cot-s0" / "straightness.json").read_text())
    assert measured["step"] == 20 and measured["windows"] == 6
    assert measured["euler-1"]["distance"] > 0 and len(measured["euler-1"]["per_dimension"]) == 2

    model = runs / "tiny" / "cot-s0" / "model.zip"
    run_script(SCRIPT, "conditions", "--episodes", "3", "--pool", "3", "--batches", "1",
               "--held-out", "50", "--encoder-from", str(model), "--out", str(runs),
               timeout=600)  # fmt: skip
    record = json.loads((runs / "conditions.json").read_text())
    kept = list(record["pca"]["variance_kept_held_out"].values())
    assert kept == sorted(kept) and 0 < kept[0] and kept[-1] <= 1  # more components, more kept
    assert record["pca"]["feature_dim"] == 2 * 50 + 2 * 2
    cot = [r for r in record["couplings"] if r["coupling"] == "cot"]
    assert {r["n_clusters"] for r in cot} == {16, 64, 256}
    assert all(0 <= r["within_cluster_variance"] <= 1 for r in cot)
    # Grouped draws give every cluster in a batch at least its m rows.
    grouped = [r for r in record["levers"] if r["rows_per_cluster"]]
    assert grouped and all(r["batch_rows_per_cluster"] >= r["rows_per_cluster"] for r in grouped)
    # The trained encoder's features: the tiny net's 4 keypoints x 2 frames + agent position.
    encoder = record["encoder_levers"]
    assert encoder["step"] == 20 and encoder["feature_dim"] == 2 * (2 * 4 + 2)
    assert {(r["n_clusters"], r["rows_per_cluster"]) for r in encoder["rows"]} >= {(64, 16)}

    run_script(SCRIPT, "speedups", "--only", "recipe", "crop by gather", "channels-last encoder",
               "--rounds", "1", "--steps", "1", "--episodes", "1", "--episode-length", "20",
               "--out", str(runs), timeout=300)  # fmt: skip
    record = json.loads((runs / "speedups.json").read_text())
    speed = record["rows"]
    # The gather crop and channels-last compute the same loss from the same weights and batch.
    assert [r["variant"] for r in speed] == ["recipe", "crop by gather", "channels-last encoder"]
    assert speed[0]["probe_loss"] == speed[1]["probe_loss"]
    assert abs(speed[0]["probe_loss"] - speed[2]["probe_loss"]) < 1e-4
    assert record["command"].endswith("--only recipe 'crop by gather' 'channels-last encoder'")

    run_script(SCRIPT, "report", "--out", str(runs), "--results", str(results), timeout=300)
    report = (results / "pusht_pixels.md").read_text()
    for heading in ("## Demos in memory", "## Learning curves", "## Final table",
                    "### COT's levers: pair lengths", "### COT's levers: short training runs",
                    "## Straightness", "### Step variants, A/B"):  # fmt: skip
        assert heading in report
    assert "| tiny | cot | 4 | 20 (20) |" in report
    # The lever's run is in the levers' table, not among the learning curves.
    assert "| lever-m4 | cot | 0 | 3 | 4 | 4 | adaptive |" in report
    assert "| EMA encoder | 64 | 16 | adaptive |" in report
    assert "| lever-m4 | cot | 4 | 10 (10) |" not in report
    assert (results / "pusht_pixels.png").stat().st_size > 0
    saved = json.loads((results / "pusht_pixels.json").read_text())
    tiny = next(r for r in saved["runs"] if r["config"]["name"] == "tiny")
    assert [p["step"] for p in tiny["points"]] == [10, 20]
    assert tiny["straightness"]["step"] == 20
    # Re-runnable: notes written under the marker survive a regeneration.
    (results / "pusht_pixels.md").write_text(report + "A note.\n")
    run_script(SCRIPT, "report", "--out", str(runs), "--results", str(results), timeout=300)
    assert (results / "pusht_pixels.md").read_text().endswith("A note.\n")

"""`benchmarks/cli_seeds.py` on its quick configuration: every run is a `cot-gym` command,
a cell of two seeds takes its standard error over seeds and a cell of one over episodes,
the reflow run retrains the same seed's COT run, the diagnostics (checkpoints along the
schedule, straightness) are reported per run, and neither a rerun nor a fresh clone (the
cache gone, the report's JSON kept) runs a command again."""

import json
import shutil

import pytest
from benchmark_test_utils import ROOT, run_script

SCRIPT = "cli_seeds.py"


def test_quick_config_runs_each_cell_once_and_reports_seed_means(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "results"
    args = ("run", "--config", "quick", "--runs", str(runs), "--results", str(results))
    stdout = run_script(SCRIPT, *args).stdout
    commands = [line for line in stdout.splitlines() if line.startswith("$ ")]
    assert len(commands) == 10  # 5 runs (cot s0, s1, cfm s0, reflow s0, cotp s0), a cell each
    assert all(" cot-gym " in f" {c} " for c in commands)
    # cotp is COT's training with a prefix to continue.
    (prefixed,) = [c for c in commands if "cotp-s0" in c and " train " in c]
    assert "--method cot " in prefixed and "--prefix-rows 9 --prefix-weighting uniform" in prefixed

    report = json.loads((results / "cli_seeds_quick.json").read_text())
    cells = report["summary"]["cells"]
    cot, cfm = cells["cot"]["euler-1"]["coverage"], cells["cfm"]["euler-1"]["coverage"]
    assert (cot["seeds"], cot["se_over"]) == (2, "seeds")
    assert (cfm["seeds"], cfm["se_over"]) == (1, "episodes")
    assert cot["mean"] == sum(cot["per_seed"]) / 2
    record = report["runs"]["cot-s1"]
    assert record["evals"]["euler-1"]["first_seed"] == 100_000
    assert len(record["evals"]["euler-1"]["coverage"]) == 2 and record["cpu_s"] > 0
    reflowed = json.loads((runs / "quick" / "reflow-s0" / "reflow.json").read_text())
    assert reflowed["teacher"].endswith("cot-s0/model.zip") and reflowed["steps"] == 2
    assert set(report["summary"]["verdicts"]) == {
        "cot euler-1 vs cfm euler-1", "reflow euler-1 vs cfm euler-1",
    }  # fmt: skip
    md = (results / "cli_seeds_quick.md").read_text()
    assert "| cot | 2 of 2 | euler-1 |" in md and "*ep*" in md

    # --along: each checkpoint (steps 2 and 4 of 4) and the raw final weights, per sampler.
    along = run_script(SCRIPT, *args, "--methods", "cot", "--seeds", "0", "--along").stdout
    assert along.count("$ ") == 2 * 3 and along.count("--weights raw") == 2
    cells = json.loads((results / "cli_seeds_quick.json").read_text())["runs"]["cot-s0"]["along"]
    assert set(cells) == {"2", "4", "raw"} and set(cells["raw"]) == {"euler-1", "midpoint-2"}
    assert "## Along the schedule" in (results / "cli_seeds_quick.md").read_text()

    # --straightness: the final models of flows, measured in process (no command runs).
    straight = run_script(SCRIPT, *args, "--methods", "cot", "reflow", "--seeds", "0",
                          "--straightness").stdout  # fmt: skip
    assert "$ " not in straight
    report = json.loads((results / "cli_seeds_quick.json").read_text())
    for key in ("cot-s0", "reflow-s0"):
        measured = report["runs"][key]["straightness"]
        assert measured["step"] == report["runs"][key]["steps"] and measured["windows"] == 8
        assert measured["euler-1"]["distance"] > 0 and measured["midpoint-2"]["distance"] > 0
    assert report["runs"]["cfm-s0"]["straightness"] is None
    assert "## Straightness" in (results / "cli_seeds_quick.md").read_text()

    # A rerun runs nothing; so does a fresh clone, from the records the JSON keeps.
    assert "$ " not in run_script(SCRIPT, *args).stdout
    shutil.rmtree(runs)
    stdout = run_script(SCRIPT, *args).stdout
    assert "$ " not in stdout and "kept cot-s1" in stdout
    assert (
        json.loads((results / "cli_seeds_quick.json").read_text())["summary"] == (report["summary"])
    )


def test_verdicts_say_ahead_level_or_below_by_two_standard_errors(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from cli_seeds import verdicts

    def coverage(mean, se, seeds=3):
        return {"coverage": {"mean": mean, "se": se, "seeds": seeds}}

    cells = {
        "cot": {"euler-1": coverage(0.90, 0.01), "midpoint-2": coverage(0.80, 0.01)},
        "cfm": {"euler-1": coverage(0.85, 0.01)},
        "dp": {"ddim-100": coverage(0.79, 0.02, seeds=1), "ddim-20": coverage(0.95, 0.01, 1)},
    }
    out = verdicts(cells)
    assert "reflow euler-1 vs cfm euler-1" not in out  # no reflow cell: no verdict
    ahead, level, below = (out["cot euler-1 vs cfm euler-1"], out["cot midpoint-2 vs dp ddim-100"],
                           out["cot midpoint-2 vs dp ddim-20"])  # fmt: skip
    assert (ahead["ahead"], ahead["level"]) == (True, False)
    assert ahead["two_se"] == pytest.approx(2 * 0.01 * 2**0.5)
    assert (level["ahead"], level["level"]) == (False, True) and level["seeds"] == [3, 1]
    assert (below["ahead"], below["level"]) == (False, False)

"""The real-time benchmark's quick mode runs end to end and reports every part it measures."""

import json
import shutil
from pathlib import Path

import pytest
from benchmark_test_utils import ROOT, run_script

TASKS = [
    # push-T's quick run is about 3 CPU minutes (its env steps cost most); PointMaze's a
    # fraction of one, so CI runs that one.
    pytest.param("pusht", "realtime_quick", "10 Hz", marks=pytest.mark.slow),
    # Camera frames and the agent position: dict windows, the CNN policy (about 1 CPU min).
    pytest.param("pusht-pixels", "realtime_pusht-pixels_quick", "10 Hz", marks=pytest.mark.slow),
    pytest.param("pointmaze-medium", "realtime_pointmaze-medium_quick", "100 Hz"),
]


@pytest.mark.parametrize(("task", "stem", "rate"), TASKS)
def test_realtime_quick_mode_writes_latencies_curves_and_jerk(tmp_path, task, stem, rate):
    run_script("realtime.py", "--quick", "--task", task, "--out", str(tmp_path))
    data = json.loads((tmp_path / f"{stem}.json").read_text())
    assert set(data["latency_ms"]) == {
        "COT euler-1", "COT midpoint-2", "CFM midpoint-4", "DP ddim-20", "DP ddim-100",
        "COT-prefix euler-1", "COT-prefix midpoint-2", "DP-prefix ddim-20",
    }  # fmt: skip
    joins = {(r["sampler"], r["join"]) for r in data["results"]}
    assert {
        ("COT midpoint-2", j) for j in ("switch", "ensemble", "rtc", "best_of_n", "bid")
    } <= joins
    # Bidirectional Decoding with a weak policy (the quick COT trained fewer steps).
    assert {r["weak_steps"] for r in data["results"] if r["join"] == "bid"} == {2}
    assert "bid" in data["latency_ms"]["COT midpoint-2"]
    # Training-time conditioning, for the flows and for Diffusion Policy.
    assert {("COT-prefix midpoint-2", "prefix"), ("DP-prefix ddim-20", "prefix")} <= joins
    assert "prefix" in data["latency_ms"]["COT-prefix midpoint-2"]
    assert "prefix" in data["latency_ms"]["DP-prefix ddim-20"]
    for row in data["results"]:
        assert 0 <= row["success"] <= 1 and row["jerk_max"] >= row["jerk_mean"] >= 0
        # A score only where the task has one (push-T's coverage); PointMaze has success only.
        assert (row["coverage"] is not None) == task.startswith("pusht")
    # Delays are converted at the task's own control rate.
    assert data["control_hz"] == float(rate.split()[0])
    text = (tmp_path / f"{stem}.md").read_text()
    assert f"control steps at {data['rate_title']}'s {rate}" in text
    assert "Does COT keep its d = 0 success up to d = 4?" in text
    assert "`bid` (Bidirectional Decoding) ran with each model's earliest checkpoint" in text
    assert (tmp_path / f"{stem}.png").stat().st_size > 0
    # Resumable: a second call finds every cell cached and evaluates nothing.
    again = run_script("realtime.py", "--quick", "--task", task, "--out", str(tmp_path))
    assert " d=" not in again.stdout.split("size tiny")[-1]


def test_supply_sets_the_actions_each_chunk_supplies(tmp_path):
    """``--supply 16`` on PointMaze (8 executed per chunk): half the chunk calls at d = 0."""
    cells = {}
    for supply, stem in ((None, "default"), (16, "supply16")):
        extra = [] if supply is None else ["--supply", str(supply)]
        run_script("realtime.py", "--quick", "--task", "pointmaze-medium", "--out",
                   str(tmp_path), "--samplers", "COT midpoint-2", "--joins", "switch",
                   "--stem", stem, *extra)  # fmt: skip
        data = json.loads((tmp_path / f"{stem}.json").read_text())
        cells[stem] = {r["delay"]: r for r in data["results"]}
        assert (
            f"each chunk supplying max({supply or 8}, d)" in (tmp_path / f"{stem}.md").read_text()
        )
    assert cells["supply16"][0]["chunk_calls"] < cells["default"][0]["chunk_calls"]


def test_delays_replace_every_sweeps_delays(tmp_path):
    run_script("realtime.py", "--quick", "--task", "pointmaze-medium", "--out", str(tmp_path),
               "--samplers", "COT midpoint-2", "--joins", "switch", "rtc", "--delays", "0", "6",
               "--stem", "delays")  # fmt: skip
    data = json.loads((tmp_path / "delays.json").read_text())
    # Only the latencies of the samplers asked for are measured (a loaded DDIM 100 model's
    # cost minutes), and the report lists them.
    assert set(data["latency_ms"]) == {"COT midpoint-2"}
    section = (tmp_path / "delays.md").read_text().split("## The delay each method")[1]
    latency_rows = section.split("\n## ")[0].splitlines()
    listed = [line.split(" | ")[0] for line in latency_rows if line.startswith("| COT ")]
    assert listed == ["| COT midpoint-2"]
    swept = {(r["join"], r["delay"]) for r in data["results"]}
    assert {("switch", 0), ("switch", 6), ("rtc", 0), ("rtc", 6)} <= swept
    assert {d for _, d in swept} == {0, 6}


def test_a_cell_does_not_depend_on_the_cells_evaluated_before_it(monkeypatch):
    from benchmark_test_utils import ROOT

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from _realtime_report import SAMPLERS
    from realtime import Benchmark, evaluate_config, quick_agents

    bench = Benchmark.named("pointmaze-medium")
    agent = quick_agents(bench)[0]["cot"]
    sampler = next(s for s in SAMPLERS if s[0] == "COT midpoint-2")

    def cell(join, delay):
        result = evaluate_config(agent, bench, sampler, join, delay, 2, 30, 8)
        return {k: v for k, v in result.items() if k != "wall_s"}  # jerk: the actions taken

    first = cell("switch", 2)
    cell("rtc", 1)  # draws noise of its own
    assert cell("switch", 2) == first


def test_seeds_evaluate_each_training_seed_and_report_their_mean(tmp_path, monkeypatch):
    """``--seeds 0 1``: every cell once per training seed's models, the report their mean with
    its standard error; a later call for seed 0 alone reports seed 0's cells only."""
    from benchmark_test_utils import ROOT

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from _realtime_report import over_seeds

    common = ["realtime.py", "--quick", "--task", "pointmaze-medium", "--out", str(tmp_path),
              "--samplers", "COT midpoint-2", "--joins", "switch", "--delays", "0", "2",
              "--stem", "seeds"]  # fmt: skip
    run_script(*common, "--seeds", "0", "1")
    data = json.loads((tmp_path / "seeds.json").read_text())
    rows = {(r["delay"], r["seed"]): r for r in data["results"]}
    assert set(rows) == {(0, 0), (0, 1), (2, 0), (2, 1)}
    # Two trainings: the tiny agents of seed 1 act otherwise than seed 0's.
    assert rows[0, 0]["jerk_mean"] != rows[0, 1]["jerk_mean"]
    pooled = {r["delay"]: r for r in over_seeds(data["results"])}
    assert pooled[0]["seeds"] == 2
    assert pooled[0]["jerk_mean"] == pytest.approx(
        (rows[0, 0]["jerk_mean"] + rows[0, 1]["jerk_mean"]) / 2
    )
    assert pooled[0]["jerk_mean_se"] == pytest.approx(
        abs(rows[0, 0]["jerk_mean"] - rows[0, 1]["jerk_mean"]) / 2
    )
    text = (tmp_path / "seeds.md").read_text()
    assert "Training seeds 0, 1" in text and " ± " in text and "(2)" in text
    assert "2 held-out seeds (100000-100001)" in text  # the evaluation's seeds, not training's
    run_script(*common, "--seeds", "0")  # cached: evaluates nothing, reports seed 0
    alone = json.loads((tmp_path / "seeds.json").read_text())
    assert {(r["delay"], r["seed"]) for r in alone["results"]} == {(0, 0), (2, 0)}
    assert " ± " not in (tmp_path / "seeds.md").read_text()


def test_report_only_without_a_cache_or_a_report_says_what_is_missing(tmp_path):
    args = ("--task", "pointmaze-medium", "--out", str(tmp_path), "--cache", str(tmp_path / "x"))
    result = run_script("realtime.py", "--report-only", *args, check=False)
    assert result.returncode == 1
    assert f"nor a report {tmp_path / 'realtime_pointmaze-medium.json'}" in result.stderr
    assert "Traceback" not in result.stderr


def test_report_only_from_a_committed_report_keeps_how_its_models_were_trained(tmp_path):
    # A fresh clone has no cache: --report-only re-renders the committed JSON, and must not
    # replace the run's facts (its models' trainer, the actions each chunk supplied) with
    # this call's defaults.
    stem = "realtime_pusht-pixels-50k-supply4"
    shutil.copy(ROOT / "docs" / "results" / f"{stem}.json", tmp_path)
    args = ("--task", "pusht-pixels", "--out", str(tmp_path), "--stem", stem,
            "--cache", str(tmp_path / "absent.jsonl"))  # fmt: skip
    run_script("realtime.py", "--report-only", *args)
    rendered = json.loads((tmp_path / f"{stem}.json").read_text())
    assert (rendered["trained_with"], rendered["supply"]) == ("cot-gym train", 4)
    md = (tmp_path / f"{stem}.md").read_text()
    assert "trained with `cot-gym train`" in md and "supplying max(4, d) actions" in md
    # Only COT midpoint-2 was evaluated: the CFM model the script also loaded is not listed.
    assert "\n| cot | 50000 |" in md and "\n| cfm |" not in md


def test_imported_reports_count_as_done_and_merge_training_seeds_run_apart(tmp_path):
    """Seeds evaluated by separate calls (other machines, whose models are gone) make one
    report: ``--report-only --import-results`` pools their cells over seeds, and a run that
    imports them evaluates none of their cells again."""
    common = ["--quick", "--task", "pointmaze-medium", "--samplers", "COT midpoint-2",
              "--joins", "switch", "--delays", "0"]  # fmt: skip
    for seed in (0, 1):
        run_script(
            "realtime.py", *common, "--seeds", str(seed), "--out", str(tmp_path / f"s{seed}")
        )
    parts = [str(tmp_path / f"s{seed}" / "realtime_pointmaze-medium_quick.json") for seed in (0, 1)]
    cells = [json.loads(Path(p).read_text())["results"][0] for p in parts]
    merged = ("--out", str(tmp_path), "--stem", "merged", "--cache", str(tmp_path / "none.jsonl"))
    run_script("realtime.py", "--report-only", *common, *merged, "--import-results", *parts)
    data = json.loads((tmp_path / "merged.json").read_text())
    assert sorted((r["seed"], r["wall_s"]) for r in data["results"]) == [
        (c["seed"], c["wall_s"]) for c in cells
    ]
    assert {"cot-s0", "cot-s1"} <= set(data["budgets"])  # a one-seed report's models, seeded
    text = (tmp_path / "merged.md").read_text()
    assert "Training seeds 0, 1" in text and "(2)" in text
    again = run_script("realtime.py", *common, "--seeds", "0", "1", "--out", str(tmp_path),
                       "--stem", "again", "--import-results", *parts)  # fmt: skip
    assert "d=0 seed" not in again.stdout  # nothing evaluated: both cells were imported
    rows = json.loads((tmp_path / "again.json").read_text())["results"]
    assert sorted(r["wall_s"] for r in rows) == sorted(c["wall_s"] for c in cells)


def test_a_report_of_another_run_is_refused_by_what_differs(tmp_path):
    report = tmp_path / "other.json"
    shutil.copy(ROOT / "docs" / "results" / "realtime_pointmaze-medium.json", report)
    result = run_script("realtime.py", "--report-only", "--task", "pusht-pixels", "--out",
                        str(tmp_path), "--import-results", str(report), check=False)  # fmt: skip
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert "is another run's report" in result.stderr
    assert "task 'pointmaze-medium', this call's 'pusht-pixels'" in result.stderr


def test_a_prefix_model_is_judged_against_its_plain_models_synchronous_cell(monkeypatch):
    """90 % of plain COT's d = 0 value within two standard errors is kept; far below is not."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from _realtime_report import _prefix_verdicts

    def row(label, join, d, coverage, se):
        return {"sampler": label, "join": join, "delay": d, "coverage": coverage,
                "coverage_se": se, "success": 0.5, "success_se": 0.01, "seeds": 3}  # fmt: skip

    rows = [row("COT midpoint-2", "switch", 0, 0.90, 0.01),
            row("COT-prefix-balanced midpoint-2", "prefix", 2, 0.80, 0.01),
            row("COT-prefix-balanced midpoint-2", "prefix", 4, 0.70, 0.01)]  # fmt: skip
    text = "\n".join(_prefix_verdicts({"results": rows, "score_name": "coverage"}))
    assert "against COT midpoint-2 at d = 0 (0.900 / 0.500)" in text
    assert "d=2: coverage 0.800 (89 %, kept)" in text  # 0.81 is 90 %: within 2 SE (0.027)
    assert "d=4: coverage 0.700 (78 %, not kept)" in text
    assert "success 0.500 (100 %, kept)" in text


def test_a_model_loaded_here_must_be_the_one_whose_cells_are_imported(monkeypatch):
    """A retraining by the same command (CPU time aside) keeps the imported budget; one of
    other settings would put two models' cells in one row, and is refused by name."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from realtime import same_model

    first = {"steps": 4000, "train_cpu_min": "3.6", "demos": 200, "network": "UnetPolicy"}
    again = {**first, "train_cpu_min": "4.7"}
    assert same_model("cot-s0", again, first) is first
    assert same_model("cot-s0", again, None) is again
    with pytest.raises(SystemExit, match=r"cot-s0 are of another model .*'steps': \(4000, 2000\)"):
        same_model("cot-s0", {**first, "steps": 2000}, first)

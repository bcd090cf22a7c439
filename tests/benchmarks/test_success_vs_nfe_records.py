"""`success_vs_nfe.py report` keeps the run records it reports on, and reads them back.

The tables must survive a deleted run cache (a new checkout, runs trained on another
machine): the JSON twin keeps every record, a later report rebuilds the same numbers from
it, and a run cached again replaces the kept record of its (task, method, seed). A report
written before records were kept has only summaries; its tasks are carried, marked, and
a new run of a task's missing method joins its carried rows when both share the budget.
"""

import json
import shutil
from pathlib import Path

from benchmark_test_utils import run_script

FLOW = ("euler-1", "euler-2", "midpoint-2", "midpoint-4", "midpoint-10")
AGENT = {
    "policy": "MlpPolicy", "policy_kwargs": {}, "batch_size": 256, "learning_rate": 1e-3,
    "horizon": 16, "n_obs_steps": 2, "n_action_steps": 8, "ema": True,
}  # fmt: skip


def sampler_record(label: str, success: list[bool]) -> dict:
    rate = sum(success) / len(success)
    record = {
        "solver": label.split("-")[0], "nfe": int(label.split("-")[1]),
        "n_episodes": len(success), "first_seed": 100000, "success": rate,
        "score_name": "mean max reward", "score": rate, "trajectory_variance": 1.0,
        "mean_length": 100.0, "episode_success": success,
        "episode_score": [float(s) for s in success], "episode_length": [100] * len(success),
    }  # fmt: skip
    return record


def write_run(out: Path, task: str, method: str, seed: int, success: list[bool]) -> None:
    """An ``evals.json`` as `run_one` writes it, every flow sampler with these episodes."""
    evals = {label: sampler_record(label, success) for label in FLOW}
    run = {
        "task": task, "method": method, "seed": seed, "obs_mode": "state",
        "demos_collected": 200, "demos": 200, "steps": 30000, "quick": False,
        "train_cpu_s": 60.0, "machine": "test machine", "trained_at": "2026-01-01 00:00 UTC",
        "agent": AGENT, "evals": evals,
    }  # fmt: skip
    folder = out / task / f"{method}-s{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "evals.json").write_text(json.dumps(run))


def report(out: Path, results: Path) -> dict:
    run_script("success_vs_nfe.py", "report", "--out", str(out), "--results", str(results))
    return json.loads((results / "success_vs_nfe.json").read_text())


def success_at(results: dict, task: str, method: str, label: str = "euler-1") -> float:
    return results["tasks"][task]["methods"][method]["samplers"][label]["success"]["mean"]


def test_a_deleted_cache_keeps_its_tables_and_a_new_run_replaces_its_kept_record(tmp_path):
    out, results = tmp_path / "runs", tmp_path / "results"
    write_run(out, "pointmaze-medium", "cfm", 0, [True, True, False, True])
    write_run(out, "pointmaze-medium", "cot", 0, [True, True, True, True])
    first = report(out, results)
    md_first = (results / "success_vs_nfe.md").read_text()

    shutil.rmtree(out)
    write_run(out, "fetch-push", "cot", 0, [False, True])
    second = report(out, results)
    assert second["tasks"]["pointmaze-medium"] == first["tasks"]["pointmaze-medium"]
    assert set(second["tasks"]) == {"pointmaze-medium", "fetch-push"}
    md_second = (results / "success_vs_nfe.md").read_text()
    section = md_first.split("## pointmaze-medium (")[1]
    assert section in md_second  # pointmaze-medium is the last task of both reports

    write_run(out, "pointmaze-medium", "cfm", 0, [False, False, False, True])
    third = report(out, results)
    assert success_at(third, "pointmaze-medium", "cfm") == 0.25  # the cached run wins
    assert success_at(third, "pointmaze-medium", "cot") == 1.0  # the kept one stays
    assert third["tasks"]["pointmaze-medium"]["seeds"] == {"cfm": [0], "cot": [0]}
    assert "carried_from" not in third["tasks"]["pointmaze-medium"]


def test_a_report_without_records_has_its_tasks_carried_and_marked(tmp_path):
    out, results = tmp_path / "runs", tmp_path / "results"
    write_run(out, "pointmaze-medium", "cot", 0, [True, False])
    old = report(out, results)
    del old["runs"]  # as reports wrote their JSON before run records were kept
    old["config"]["date"] = "2026-01-02 00:00 UTC"
    (results / "success_vs_nfe.json").write_text(json.dumps(old))

    shutil.rmtree(out)
    write_run(out, "fetch-push", "cfm", 0, [True, True])
    new = report(out, results)
    carried = new["tasks"]["pointmaze-medium"]
    assert carried["carried_from"] == "2026-01-02 00:00 UTC"
    assert carried["methods"] == old["tasks"]["pointmaze-medium"]["methods"]
    assert list(new["runs"]) == ["fetch-push"]
    md = (results / "success_vs_nfe.md").read_text()
    assert "**Carried over from the report of 2026-01-02 00:00 UTC**" in md

    # A cached run of another method joins the carried rows (same budget and settings);
    # a comparison between a carried and a new method needs episodes, so it is left out.
    write_run(out, "pointmaze-medium", "ot", 0, [False, False])
    joined = report(out, results)
    task = joined["tasks"]["pointmaze-medium"]
    assert "carried_from" not in task
    assert task["carried_methods"] == {"cot": "2026-01-02 00:00 UTC"}
    assert task["methods"]["cot"] == old["tasks"]["pointmaze-medium"]["methods"]["cot"]
    assert success_at(joined, "pointmaze-medium", "ot") == 0.0
    assert task["verdicts"]["ot_vs_cot"] == {}
    assert not any("missing" in note and "COT" in note for note in task["notes"])
    md = (results / "success_vs_nfe.md").read_text()
    assert "**COT carried over from the report of 2026-01-02 00:00 UTC**" in md
    assert "not computed (COT carried over from an earlier report without its episodes)" in md
    shutil.rmtree(out)  # the joined rows survive a deleted cache too
    assert report(out, results)["tasks"]["pointmaze-medium"] == task

    # A cached run of the carried method replaces its carried row.
    write_run(out, "pointmaze-medium", "cot", 0, [False, False])
    replaced = report(out, results)
    assert "carried_methods" not in replaced["tasks"]["pointmaze-medium"]
    assert success_at(replaced, "pointmaze-medium", "cot") == 0.0
    assert success_at(replaced, "pointmaze-medium", "ot") == 0.0  # kept from its record


def test_carried_rows_are_dropped_beside_runs_with_another_budget(tmp_path):
    out, results = tmp_path / "runs", tmp_path / "results"
    write_run(out, "pointmaze-medium", "cot", 0, [True, False])
    old = report(out, results)
    del old["runs"]
    (results / "success_vs_nfe.json").write_text(json.dumps(old))
    shutil.rmtree(out)
    write_run(out, "pointmaze-medium", "cfm", 0, [True, True])
    run = out / "pointmaze-medium" / "cfm-s0" / "evals.json"
    record = json.loads(run.read_text())
    run.write_text(json.dumps({**record, "steps": 10000}))
    task = report(out, results)["tasks"]["pointmaze-medium"]
    assert set(task["methods"]) == {"cfm"}
    assert "carried_methods" not in task


def test_a_run_whose_record_the_report_keeps_is_not_trained_again(tmp_path):
    # A new checkout has the JSON but no cache: `run --seeds 2` must not retrain seed 0.
    out, results = tmp_path / "runs", tmp_path / "results"
    write_run(out, "pointmaze-medium", "cfm", 0, [True, False, True, True])
    write_run(out, "pointmaze-medium", "cot", 0, [True, True, True, True])
    first = report(out, results)
    shutil.rmtree(out)
    stdout = run_script(
        "success_vs_nfe.py", "run", "--tasks", "pointmaze-medium", "--methods", "cfm", "cot",
        "--eval-episodes", "4", "--out", str(out), "--results", str(results), timeout=300,
    ).stdout  # fmt: skip
    assert "kept pointmaze-medium cfm-s0" in stdout and "kept pointmaze-medium cot-s0" in stdout
    assert "trained" not in stdout and "evaluated" not in stdout
    assert not (out / "datasets").exists()  # no demos collected for nothing
    again = json.loads((results / "success_vs_nfe.json").read_text())
    assert again["tasks"]["pointmaze-medium"] == first["tasks"]["pointmaze-medium"]

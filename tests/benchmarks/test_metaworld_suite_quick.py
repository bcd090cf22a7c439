"""The Meta-World protocol end to end on tiny budgets: the expert check decides which tasks
enter their group (a group whose expert fails is left out, with a message), each included
task trains every method on exactly its demo count and fills its sampler grid, the group
and task tables carry standard errors over seeds, a rerun retrains nothing, even where
the run cache is gone (a fresh clone resumes from the records the committed JSON keeps), and
the camera's configuration trains from pixels and sets its tables beside the state ones."""

import json
import shutil

from benchmark_test_utils import ROOT, run_script

SCRIPT = "metaworld_suite.py"
GRID = {
    "cot": {("euler", 1), ("midpoint", 2), ("midpoint", 4)},
    "cfm": {("euler", 1), ("midpoint", 2), ("midpoint", 4)},
    "ot": {("midpoint", 2)},
    "dp": {("ddim", 10), ("ddim", 100)},
}


def test_groups_hold_every_meta_world_task_once_as_3d_diffusion_policy_sizes_them(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from metaworld_suite import GROUPS

    from cot_gym.suites.metaworld import metaworld_env_names

    assert {g: len(ts) for g, ts in GROUPS.items()} == {
        "easy": 28, "medium": 11, "hard": 6, "very-hard": 5,
    }  # fmt: skip
    names = sorted(n for ts in GROUPS.values() for n in ts)
    assert names == sorted(n.removesuffix("-v3") for n in metaworld_env_names())


def test_quick_protocol_runs_included_tasks_and_leaves_out_a_failing_experts_group(
    tmp_path, monkeypatch
):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from _metaworld_ddim import DDIM_GRID

    runs, results = tmp_path / "runs", tmp_path / "results"
    # An expert record of a task whose expert succeeds 5 times in its 40 tries: too few for
    # 10 demos, so its task (the very-hard group's only one asked for) must be left out.
    results.mkdir()
    failing = {
        "task": "mw-stick-pull", "episodes": 40, "success_rate": 0.125, "mean_length": 400.0,
        "s_per_episode": 1.0, "success_seeds": [1, 4, 9, 20, 33],
    }  # fmt: skip
    (results / "metaworld_experts.json").write_text(
        json.dumps({"machine": "test", "date": "-", "tasks": {"mw-stick-pull": failing}})
    )
    args = ("--quick", "--tasks", "mw-push", "mw-stick-pull", "--seeds", "2")
    args += ("--out", str(runs), "--results", str(results))
    stdout = run_script(SCRIPT, *args).stdout

    assert "mw-stick-pull (very-hard) left out" in stdout
    assert "the very-hard group left out" in stdout
    assert not (runs / "mw-stick-pull").exists()
    report = json.loads((results / "metaworld.json").read_text())
    summary = report["summary"]
    assert summary["tasks"]["mw-stick-pull"]["status"] == "left out"
    assert summary["tasks"]["mw-push"]["status"] == "in"
    assert summary["tasks"]["mw-assembly"]["status"] == "expert not checked"  # not asked for
    assert summary["groups"]["very-hard"]["included"] == 0
    md = (results / "metaworld.md").read_text()
    assert "**Left out:** mw-stick-pull (very-hard) left out" in md
    assert "| mw-stick-pull (left out) | very-hard |" in md

    experts = json.loads((results / "metaworld_experts.json").read_text())["tasks"]
    assert experts["mw-push"]["episodes"] == 40  # checked here, 4 tries per demo
    for method, grid in GRID.items():
        for seed in (0, 1):
            record = json.loads((runs / "mw-push" / f"{method}-s{seed}" / "evals.json").read_text())
            assert record["demos"] == 10  # exactly the protocol's demo count, failures dropped
            assert record["steps"] == 20 and record["obs_mode"] == "state"
            assert {(e["solver"], e["nfe"]) for e in record["evals"].values()} == grid
            assert all(e["n_episodes"] == 2 for e in record["evals"].values())
    hard = summary["groups"]["hard"]
    assert hard["done_per_seed"] == {"0": 1, "1": 1}  # mw-push at both seeds
    for cell in hard["cells"].values():
        assert cell["n"] == 2 and cell["se"] is not None and 0.0 <= cell["mean"] <= 1.0
    assert set(hard["verdicts"]) == {
        "COT Euler 1 within 2 SE of DP DDIM 100",
        "COT Euler 1 ahead of CFM Euler 1",
    }
    assert summary["tasks"]["mw-push"]["seeds_done"] == [0, 1]
    assert summary["tasks"]["mw-push"]["cpu_min"] > 0
    assert "| hard | s0: 1, s1: 1 of 1 (6 in group) | 0, 1 |" in md
    assert (results / "metaworld.png").stat().st_size > 1000

    # The same command again: every model and evaluation is cached, nothing is redone.
    models = {p: p.stat().st_mtime_ns for p in runs.glob("*/*/model.zip")}
    assert len(models) == 8
    stdout = run_script(SCRIPT, *args).stdout
    assert not [line for line in stdout.splitlines() if line.startswith(("trained", "evaluated"))]
    assert {p: p.stat().st_mtime_ns for p in runs.glob("*/*/model.zip")} == models

    # A run filtered to one group and method still writes the whole protocol's report.
    before = json.loads((results / "metaworld.json").read_text())["summary"]
    run_script(SCRIPT, "--quick", "--groups", "hard", "--tasks", "mw-push", "--methods", "cot",
               "--seeds", "2", "--out", str(runs), "--results", str(results))  # fmt: skip
    after = json.loads((results / "metaworld.json").read_text())["summary"]
    assert set(after["groups"]) == {"easy", "medium", "hard", "very-hard"}
    assert after == before

    # Diffusion Policy's DDIM grid on the cached seed-0 model: one cell per grid setting.
    run_script(SCRIPT, "ddim", "--quick", "--tasks", "mw-push", "--seeds", "2",
               "--eval-episodes", "2", "--out", str(runs), "--results", str(results))  # fmt: skip
    grid = json.loads((results / "metaworld_ddim.json").read_text())["rows"]
    assert {(r["nfe"], r["clip_sample"], r["spacing"]) for r in grid} == set(DDIM_GRID)
    assert {r["task"] for r in grid} == {"mw-push"} and all(r["episodes"] == 2 for r in grid)
    assert "| mw-push | " in (results / "metaworld.md").read_text().split("DDIM grid")[1]

    # A fresh clone: the cache is gone, the report's JSON kept the records. Nothing is
    # trained or collected again, and the tables are the same.
    tables = (results / "metaworld.json").read_text()
    shutil.rmtree(runs)
    stdout = run_script(SCRIPT, *args).stdout
    assert "kept mw-push s0" in stdout and "kept mw-push s1" in stdout
    assert not [line for line in stdout.splitlines() if line.startswith(("trained", "evaluated"))]
    assert not list(runs.glob("*/*/model.zip")) and not (runs / "datasets").exists()
    assert (
        json.loads((results / "metaworld.json").read_text())["summary"]["tasks"]["mw-push"]
        == json.loads(tables)["summary"]["tasks"]["mw-push"]
    )

    # The camera: the same protocol from pixels, its own runs and report, compared with the
    # state report on the (task, seed) pairs both have.
    pixel_runs = tmp_path / "pixel-runs"
    state_report = (results / "metaworld.json").read_text()
    run_script(SCRIPT, "--quick", "--obs", "pixels_agent_pos", "--tasks", "mw-push",
               "--out", str(pixel_runs), "--results", str(results))  # fmt: skip
    for method, grid in GRID.items():
        record = json.loads((pixel_runs / "mw-push" / f"{method}-s0" / "evals.json").read_text())
        assert record["obs_mode"] == "pixels_agent_pos" and record["demos"] == 10
        assert {(e["solver"], e["nfe"]) for e in record["evals"].values()} == grid
        assert record["agent"]["policy"] == "CnnUnetPolicy"
    assert not (pixel_runs / "mw-push" / "cot-s1").exists()  # one seed from the camera
    pixels = json.loads((results / "metaworld_pixels.json").read_text())
    assert set(pixels["summary"]["groups"]) == {"hard", "very-hard"}
    assert pixels["carry_over"]["hard"]["pairs"] == [["mw-push", 0]]
    cell = pixels["carry_over"]["hard"]["cells"]["COT euler-1"]
    state_success = json.loads(tables)["runs"]["mw-push"]["cot"][0]["evals"]["euler-1"]["success"]
    assert cell["state"] == state_success
    assert "## Camera against state" in (results / "metaworld_pixels.md").read_text()
    assert (results / "metaworld.json").read_text() == state_report  # untouched


def test_a_group_counts_only_seeds_with_every_task_done_once_one_has(monkeypatch):
    """Seed 0 has both tasks of a group, seed 1 only the easy one: the group's cell is seed
    0's two-task mean, not the mean of seed 0's two tasks and seed 1's easy one."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from _metaworld_report import summarise

    def run(seed, success):
        evals = {"euler-1": {"success": success, "episode_success": [success >= 0.5] * 4}}
        return {"seed": seed, "evals": evals, "train_cpu_s": 1.0}

    runs = {
        "mw-easy": {m: [run(0, 1.0), run(1, 1.0)] for m in ("cot", "dp")},
        "mw-hard": {m: [run(0, 0.0)] for m in ("cot", "dp")},
    }
    config = {
        "samplers": {"cot": [["euler", 1]], "dp": [["euler", 1]]},
        "groups": {"g": ["easy", "hard"]}, "included": {"g": ["mw-easy", "mw-hard"]},
        "left_out": {}, "seeds": {"g": 2}, "demos": 10, "expert_episodes": {},
    }  # fmt: skip
    summary = summarise(runs, {}, config)
    group = summary["groups"]["g"]
    assert group["done_per_seed"] == {"0": 2, "1": 1}
    assert group["seeds_counted"] == [0]
    assert group["cells"]["COT euler-1"]["mean"] == 0.5  # not (0.5 + 1.0) / 2
    # A task's row too: seed 1 with only COT done must not enter COT's cell alone.
    runs["mw-hard"]["cot"].append(run(1, 1.0))
    row = summarise(runs, {}, config)["tasks"]["mw-hard"]
    assert row["seeds_done"] == [0] and row["cells"]["COT euler-1"]["mean"] == 0.0
    runs["mw-hard"]["cot"].pop()
    assert summary["tasks"]["mw-easy"]["cells"]["COT euler-1"]["n"] == 2
    runs["mw-hard"] = {m: [run(0, 0.0), run(1, 0.0)] for m in ("cot", "dp")}
    group = summarise(runs, {}, config)["groups"]["g"]
    assert group["seeds_counted"] == [0, 1] and group["cells"]["COT euler-1"]["n"] == 2
    # Before any seed has the whole group, the seeds done so far are shown as they are.
    runs["mw-hard"] = {}
    group = summarise(runs, {}, config)["groups"]["g"]
    assert group["seeds_counted"] == [0, 1] and group["cells"]["COT euler-1"]["mean"] == 1.0

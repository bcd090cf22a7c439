"""A push-T recipe run stopped with ``--stop-at`` and continued with ``--resume`` is the
uninterrupted run: same curve points (same weights, EMA and schedule) and the same model."""

import argparse
import importlib.util
import json
import subprocess
from pathlib import Path

from benchmark_test_utils import ROOT, run_script

SCRIPT = "pusht_recipe.py"
TINY = [
    "--name", "tiny", "--method", "cot", "--episodes", "6", "--pool", "6", "--steps", "60",
    "--eval-every", "30", "--eval-episodes", "2", "--episode-steps", "40", "--batch-size", "16",
    "--policy-kwargs", '{"hidden_dim": 32, "n_blocks": 1}', "--n-clusters", "4",
]  # fmt: skip


def recipe(out: Path, *extra: str, check: bool = True) -> subprocess.CompletedProcess:
    return run_script(SCRIPT, "run", *TINY, "--out", str(out), *extra, timeout=600, check=check)


def scores(out: Path) -> list[dict]:
    curve = (out / "tiny" / "cot-s0" / "curve.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if "_s" not in k} for line in curve]


def test_a_stopped_run_resumes_to_the_uninterrupted_run(tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    recipe(whole)
    split.mkdir()
    (split / "datasets").symlink_to(whole / "datasets")  # the same demos, collected once
    recipe(split, "--stop-at", "30")
    assert [p["step"] for p in scores(split)] == [30]

    refused = recipe(split, "--resume", "--lr", "0.01", check=False)
    assert refused.returncode != 0 and "other settings" in refused.stderr

    recipe(split, "--resume")
    assert scores(split) == scores(whole)
    config = json.loads((split / "tiny" / "cot-s0" / "config.json").read_text())
    assert [r["step"] for r in config["resumed"]] == [30]

    finished = recipe(split, "--resume", check=False)
    assert finished.returncode != 0 and "nothing to train" in finished.stderr


def test_execution_grades_the_latest_model_at_each_executed_count_once(tmp_path):
    recipe(tmp_path)
    recipe(tmp_path, "--method", "dp", "--n-action-steps", "4")
    graded = {"cot": ({"midpoint-2", "euler-1"}, 8), "dp": ({"ddim-20", "ddim-100"}, 4)}
    models = {m: tmp_path / "tiny" / f"{m}-s0" / "model.zip" for m in graded}
    saved = {m: model.stat().st_mtime_ns for m, model in models.items()}
    dp_curve = (models["dp"].parent / "curve.jsonl").read_text().splitlines()
    # DDIM 100 is evaluated only where the run stops, DDIM 20 at every checkpoint.
    assert [sorted(json.loads(line)) for line in dp_curve] == [
        ["ddim-20", "step", "train_cpu_s", "wall_s"],
        ["ddim-100", "ddim-20", "step", "train_cpu_s", "wall_s"],
    ]
    run_script(SCRIPT, "execution", "--eval-episodes", "2", "--episode-steps", "40",
               "--out", str(tmp_path), timeout=600)  # fmt: skip
    for method, (samplers, trained) in graded.items():
        record = json.loads((models[method].parent / "execution.json").read_text())
        assert record["step"] == 60 and record["trained_n_action_steps"] == trained
        assert record["episode_steps"] == 40
        assert set(record["scores"]) == {"8", "4", "2"}
        for scores_at in record["scores"].values():
            assert set(scores_at) == samplers
            assert all(0.0 <= s["coverage"] <= 1.0 for s in scores_at.values())
        assert models[method].stat().st_mtime_ns == saved[method]  # not rewritten
    again = run_script(SCRIPT, "execution", "--out", str(tmp_path), timeout=600)
    assert "model.zip" not in again.stdout  # graded at this step already: skipped


def test_no_final_samplers_leaves_the_slow_samplers_out_of_the_stop_too(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("pusht_recipe", ROOT / "benchmarks" / SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    chosen_by_call = []

    def evaluate_samplers(agent, samplers, *rest):
        chosen_by_call.append([f"{solver}-{nfe}" for solver, nfe in samplers])
        return {}

    monkeypatch.setattr(module, "evaluate_samplers", evaluate_samplers)
    for final_samplers in (True, False):
        args = argparse.Namespace(
            final_samplers=final_samplers, eval_episodes=2, obs="keypoints", episode_steps=40
        )
        evaluate = module.curve_evaluation(module.DP_SAMPLERS, args)
        evaluate(None, False)
        evaluate(None, True)
    assert chosen_by_call == [["ddim-20"], ["ddim-20", "ddim-100"], ["ddim-20"], ["ddim-20"]]

"""`success_vs_nfe.py import-recipe` takes only push-T recipe runs that are its own run."""

import json
from pathlib import Path

import numpy as np
from benchmark_test_utils import run_script

from agents import CotAgent

RECIPE_CONFIG = {
    "method": "cot", "seed": 0, "obs": "keypoints", "episodes": 1000, "pool": 1000,
    "policy": "UnetPolicy", "policy_kwargs": json.dumps({"preset": "small"}), "horizon": 16,
    "n_obs_steps": 2, "n_action_steps": 2, "batch_size": 64, "lr": 5e-4,
    "lr_warmup_steps": None, "n_clusters": None, "time_beta": None, "coupling_batch": None,
    "steps": 30000, "machine": "test", "date": "2026-01-01 00:00 UTC",
}  # fmt: skip


def recipe_run(root: Path, **changes) -> Path:
    run = root / "cot-s0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({**RECIPE_CONFIG, **changes}))
    episode = {
        "observations": np.zeros((20, 2), np.float32),
        "actions": np.zeros((19, 2), np.float32),
    }
    agent = CotAgent("MlpPolicy", horizon=4, n_obs_steps=1, n_action_steps=2, batch_size=4)
    agent.learn([episode], n_steps=1, progress_bar=False).save(run / "model.zip")
    (run / "curve.jsonl").write_text(json.dumps({"step": 1, "train_cpu_s": 1.0}) + "\n")
    return root


def import_recipe(recipe: Path, out: Path):
    return run_script(
        "success_vs_nfe.py", "import-recipe", "--recipe", str(recipe), "--out", str(out),
        timeout=300, check=False,
    )  # fmt: skip


def test_a_recipe_run_of_other_settings_is_refused_by_name(tmp_path):
    result = import_recipe(recipe_run(tmp_path / "recipe", lr=1e-3, coupling_batch=1024), tmp_path)
    assert result.returncode != 0
    assert "not this script's pusht run" in result.stderr
    assert "'lr': (0.001, 0.0005)" in result.stderr and "'coupling_batch': 1024" in result.stderr
    assert not (tmp_path / "pusht").exists()


def test_an_unfinished_recipe_run_is_skipped_by_name_and_not_imported(tmp_path):
    recipe = recipe_run(tmp_path / "recipe")
    just_started = recipe / "ot-s0"  # config written, no model saved yet
    just_started.mkdir()
    (just_started / "config.json").write_text(json.dumps({**RECIPE_CONFIG, "method": "ot"}))
    result = import_recipe(recipe, tmp_path / "out")
    assert result.returncode == 0, result.stderr
    assert "cot-s0: at step 1 of 30000" in result.stdout
    assert "ot-s0: no model saved yet" in result.stdout
    assert not (tmp_path / "out" / "pusht").exists()


PIXEL_NETWORK = {"preset": "small", "obs_encoder_kwargs": {"backbone": "small-cnn"}}
PIXEL_CONFIG = {
    **RECIPE_CONFIG, "obs": "pixels_agent_pos", "policy": "CnnUnetPolicy",
    "policy_kwargs": json.dumps(PIXEL_NETWORK), "steps": 50000,
}  # fmt: skip


def import_pixels(recipe: Path, out: Path):
    return run_script(
        "success_vs_nfe.py", "import-recipe", "--tasks", "pusht-pixels", "--recipe", str(recipe),
        "--out", str(out), timeout=300, check=False,
    )  # fmt: skip


def test_pixel_runs_are_taken_at_the_budget_step_of_their_longer_schedule(tmp_path):
    recipe = recipe_run(tmp_path / "recipe", **PIXEL_CONFIG)
    result = import_pixels(recipe, tmp_path / "out")
    assert result.returncode == 0, result.stderr
    assert "cot-s0: at step 1 of 15000" in result.stdout
    # A run on a schedule of other length is another run, even at the same step.
    (recipe / "cot-s0" / "config.json").write_text(json.dumps({**PIXEL_CONFIG, "steps": 15000}))
    result = import_pixels(recipe, tmp_path / "out")
    assert result.returncode != 0
    assert "not this script's pusht-pixels run" in result.stderr
    assert "'steps': (15000, 50000)" in result.stderr
    assert not (tmp_path / "out" / "pusht-pixels").exists()

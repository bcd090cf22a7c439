"""Hostile inputs to the Gymnasium side and the CLI: each raises (or clips, where the field's
convention is to clip) with a message naming what was wrong and what was expected; the CLI
reports a user error in one line and exits 2 (issue 10, part 2). The agent-side cases are in
tests/agents/test_hostile_agent_inputs.py.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import cot_gym  # noqa: F401  (registers cot_gym/PushT-v0)
from cot_gym import collect as collect_module
from cot_gym.cli import main
from cot_gym.collect import collect_dataset
from cot_gym.envs.pusht import PushTEnv
from cot_gym.evaluate import evaluate
from cot_gym.wrappers import ActionChunk


# ---------------------------------------------------------------- non-finite actions
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_action_chunk_refuses_non_finite_chunks(bad: float) -> None:
    env = ActionChunk(PushTEnv(render_mode=None), horizon=4, n_obs_steps=2, n_action_steps=2)
    env.reset(seed=0)
    chunk = np.full((4, 2), 256.0)
    chunk[2, 1] = bad
    with pytest.raises(
        ValueError, match=r"action chunk must be finite, got NaN or inf in rows \[2\]"
    ):
        env.step(chunk)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_pusht_refuses_non_finite_actions(bad: float) -> None:
    env = PushTEnv(render_mode=None)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be a finite target \(x, y\) in px, got"):
        env.step(np.array([bad, 100.0]))


def test_pusht_clips_out_of_bounds_actions_to_the_workspace() -> None:
    clipped, unclipped = PushTEnv(render_mode=None), PushTEnv(render_mode=None)
    clipped.reset(seed=0), unclipped.reset(seed=0)
    for _ in range(5):
        obs, *_ = clipped.step(np.array([1e4, -300.0]))
        expected, *_ = unclipped.step(np.array([512.0, 0.0]))
        np.testing.assert_array_equal(obs, expected)
        assert clipped.observation_space.contains(obs)


@pytest.mark.parametrize(
    ("state", "message"),
    [
        (
            [600.0, 100.0, 256.0, 256.0, 0.0],
            r"positions .* must lie in the workspace \[0, 512\], got \[600\.0",
        ),
        ([100.0, 100.0, -5.0, 256.0, 0.0], r"positions .* must lie in the workspace \[0, 512\]"),
        ([100.0, 100.0, 256.0, 256.0, np.nan], r"reset_to_state must be 5 finite numbers"),
        ([1.0, 2.0], r"reset_to_state must be 5 finite numbers"),
        (["a", "b", "c", "d", "e"], r"reset_to_state must be 5 finite numbers"),
    ],
    ids=["agent-outside", "block-outside", "nan", "too-short", "strings"],
)
def test_pusht_refuses_a_reset_state_outside_the_workspace(state: list, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PushTEnv(render_mode=None).reset(options={"reset_to_state": state})


# ---------------------------------------------------------------- evaluate
class _NanPolicy:
    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, None]:
        return np.full((len(observation), 2), np.nan, np.float32), None


def test_evaluate_refuses_a_policy_that_returns_nan() -> None:
    with pytest.raises(
        ValueError, match=r"policy\.predict returned NaN or inf actions for sub-env"
    ):
        evaluate(
            _NanPolicy(),
            lambda: gym.make("cot_gym/PushT-v0", render_mode=None),
            n_episodes=1,
            n_envs=1,
            vectorization="sync",
        )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"n_episodes": "3"}, r"n_episodes must be an integer >= 1, got '3'"),
        ({"n_envs": 1.5}, r"n_envs must be an integer >= 1, got 1\.5"),
        ({"n_envs": 0}, r"n_envs must be an integer >= 1, got 0"),
    ],
    ids=["n-episodes-str", "n-envs-float", "n-envs-0"],
)
def test_evaluate_refuses_bad_counts(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        evaluate(_NanPolicy(), lambda: PushTEnv(render_mode=None), **kwargs)


@pytest.mark.parametrize("coefficient", ["0.1", True, np.nan])
def test_action_chunk_refuses_a_bad_ensembling_coefficient(coefficient: Any) -> None:
    with pytest.raises(ValueError, match=r"temporal_ensemble must be a finite number or None"):
        ActionChunk(PushTEnv(render_mode=None), horizon=4, temporal_ensemble=coefficient)


# ---------------------------------------------------------------- collect
class _Endless(gym.Env):
    """An env with no time limit that never terminates."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action: np.ndarray):
        return np.zeros(1, np.float32), 0.0, False, False, {}


class _Idle:
    def reset(self, obs: Any, info: Any) -> None:
        pass

    def act(self, obs: Any) -> np.ndarray:
        return np.zeros(1, np.float32)


def test_collect_bounds_an_endless_episode(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(collect_module, "MAX_STEPS_WITHOUT_TIME_LIMIT", 50)
    with pytest.raises(
        RuntimeError,
        match=r"ran 50 steps without terminating: the env has no "
        r"time limit .*TimeLimit or pass max_steps",
    ):
        collect_dataset(
            _Endless, lambda env, seed: _Idle(), 1, "endless-v0", root=tmp_path, progress=False
        )
    # With max_steps the episode is cut there (truncated), as documented.
    result = collect_dataset(
        _Endless,
        lambda env, seed: _Idle(),
        1,
        "endless-v0",
        root=tmp_path,
        keep_failed=True,
        max_steps=7,
        progress=False,
    )
    assert result.dataset.total_steps == 7


def test_collect_into_a_file_fails_before_collecting(tmp_path: Path) -> None:
    target = tmp_path / "datasets.txt"
    target.write_text("not a folder")

    def never() -> gym.Env:
        raise AssertionError("collected before checking the datasets folder")

    with pytest.raises(NotADirectoryError, match=r"the datasets folder must be a folder, but "):
        collect_dataset(never, lambda env, seed: _Idle(), 1, "x-v0", root=target)


# ---------------------------------------------------------------- the CLI: one line, exit 2
def _truncated_archive(tmp: Path) -> str:
    path = tmp / "model.zip"
    path.write_bytes(b"PK\x03\x04 cut short")
    return str(path)


CLI_CASES = {
    "missing-model": (
        lambda tmp: ["eval", "--model", str(tmp / "missing.zip")],
        "cot-gym eval: error: no agent archive at",
    ),
    "bad-archive": (
        lambda tmp: ["eval", "--model", _truncated_archive(tmp)],
        "cot-gym eval: error: ",
    ),
    "unknown-task": (
        lambda tmp: ["collect", "--task", "no-such-task", "--episodes", "1"],
        "cot-gym collect: error: unknown task 'no-such-task'",
    ),
    "collect-out-is-a-file": (
        lambda tmp: [
            "collect",
            "--task",
            "pusht",
            "--episodes",
            "1",
            "--out",
            str(_file(tmp / "f")),
        ],
        "cot-gym collect: error: the datasets folder must be a folder",
    ),
    "bad-learning-rate": (
        lambda tmp: [
            "train",
            "--lr",
            "-1",
            "--out",
            str(tmp / "run"),
            "--datasets-dir",
            str(tmp / "none"),
        ],
        "cot-gym train: error: learning_rate must be a finite number > 0, got -1.0",
    ),
    "bad-option-value": (
        lambda tmp: ["train", "--steps", "0"],
        "cot-gym train: error: argument --steps: expected an integer >= 1, got '0'",
    ),
    "unknown-benchmark": (lambda tmp: ["bench", "nope"], "cot-gym bench: error: unknown benchmark"),
}


def _file(path: Path) -> Path:
    path.write_text("a file")
    return path


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_user_error_is_one_line_and_exit_2(case: str, tmp_path: Path, capsys) -> None:
    make_argv, start = CLI_CASES[case]
    with pytest.raises(SystemExit) as info:
        main(make_argv(tmp_path))
    assert info.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(start), err
    assert not (tmp_path / "none").exists()  # nothing collected for a bad setting


def test_console_script_exits_2_without_a_traceback(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "cot_gym.cli", "eval", "--model", str(tmp_path / "m.zip")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"cot-gym eval: error: no agent archive at {str(tmp_path / 'm.zip')!r}"
    ]

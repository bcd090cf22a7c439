"""Minari -> LeRobot -> learn gives Minari's windows; the ecosystems' push-T datasets train
agents that run in cot_gym/PushT (``cot-gym train --dataset``, ``cot-gym export-dataset``)."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from ecosystem_files import episodes, write_dp_pusht_zarr, write_lerobot_v3
from lerobot_features import load_frames

import cot_gym  # noqa: F401  (registers cot_gym/PushT-v0)
from agents.data import Demonstrations, WindowDataset
from agents.datasets import open_dataset
from cot_gym.cli import main
from cot_gym.collect import collect_dataset

BACK = ["observation.image=pixels", "observation.state=agent_pos"]


class Wiggle:
    """Pushes towards points around the agent: a cheap stand-in for the expert."""

    def __init__(self, env: gym.Env, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, observation, info) -> None:
        pass

    def act(self, observation) -> np.ndarray:
        return np.clip(observation["agent_pos"] + self.rng.normal(0, 30, 2), 0, 512)


@pytest.fixture(scope="module")
def minari_pusht(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("minari")
    result = collect_dataset(
        lambda: gym.make("cot_gym/PushT-v0", obs_type="pixels_agent_pos"), Wiggle, 3,
        "pusht-wiggle-v0", keep_failed=True, max_steps=12, root=root, progress=False,
    )  # fmt: skip
    return result.path


def windows(dataset) -> dict:
    demos = Demonstrations.from_dataset(dataset)
    data = WindowDataset(demos, horizon=8, n_obs_steps=2, n_action_steps=4)
    return data.batch(np.arange(len(data)))


def test_minari_to_lerobot_png_gives_the_same_windows(minari_pusht: Path, tmp_path: Path) -> None:
    assert main(["export-dataset", "--dataset", str(minari_pusht), "--out", str(tmp_path / "lr"),
                 "--codec", "png", "--data-files-size-in-mb", "0.01"]) == 0  # fmt: skip
    assert len(list((tmp_path / "lr").glob("data/chunk-000/file-*.parquet"))) == 3  # one each
    assert len(load_frames(tmp_path / "lr", tmp_path / "hf")) == 36  # as LeRobot loads them
    source = open_dataset(tmp_path / "lr", obs_keys=BACK)
    assert source.info["fps"] == 10.0  # PushT's render_fps, found from the Minari env spec
    expected, got = windows(str(minari_pusht)), windows(source)
    np.testing.assert_array_equal(got["actions"], expected["actions"])
    for key in ("pixels", "agent_pos"):
        np.testing.assert_array_equal(got["obs"][key], expected["obs"][key])


def test_minari_to_lerobot_av1_keeps_arrays_and_frames(minari_pusht: Path, tmp_path: Path) -> None:
    from cot_gym.export_dataset import export_lerobot

    folder = export_lerobot(str(minari_pusht), tmp_path / "lr", codec="av1")
    info = open_dataset(folder).reader.info
    assert info["features"]["observation.image"]["info"]["video.codec"] == "av1"
    assert (folder / "videos/observation.image/chunk-000/file-000.mp4").is_file()
    assert len(load_frames(folder, tmp_path / "hf")) == 36
    stats = json.loads((folder / "meta/stats.json").read_text())  # LeRobot normalises by these
    assert np.shape(stats["observation.image"]["mean"]) == (3, 1, 1)
    assert len(stats["observation.state"]["max"]) == 2 and len(stats["action"]["min"]) == 2
    expected, got = windows(str(minari_pusht)), windows(open_dataset(folder, obs_keys=BACK))
    np.testing.assert_array_equal(got["actions"], expected["actions"])
    np.testing.assert_array_equal(got["obs"]["agent_pos"], expected["obs"]["agent_pos"])
    # Images in [-1, 1]: AV1 at LeRobot's crf 30 is lossy, but each frame stays its own.
    error = np.abs(got["obs"]["pixels"] - expected["obs"]["pixels"])
    assert error.mean() < 0.05, error.mean()


def run_in_pusht(model: Path, obs_mode: str) -> None:
    from agents import CotAgent

    agent = CotAgent.load(model, device="cpu")
    env = gym.make("cot_gym/PushT-v0", obs_type=obs_mode)
    obs, _ = env.reset(seed=0)
    state = None
    for step in range(3):
        action, state = agent.predict(obs, state=state, episode_start=np.array([step == 0]))
        assert action.shape == env.action_space.shape and np.isfinite(action).all()
        obs, *_ = env.step(action)


def train(dataset: Path, out: Path, obs_mode: str, *extra: str) -> Path:
    assert main(["train", "--task", "pusht", "--obs", obs_mode, "--dataset", str(dataset),
                 "--steps", "2", "--batch-size", "4", "--num-workers", "0", "--n-clusters", "2",
                 "--eval-episodes", "0", "--checkpoint-every", "0", "--no-progress",
                 "--out", str(out), *extra]) == 0  # fmt: skip
    return out / "model.zip"


def test_lerobot_pusht_layout_trains_an_agent_for_pusht(tmp_path: Path) -> None:
    # The Hub's lerobot/pusht: 96x96 AV1 observation.image, 2-D observation.state, 10 fps.
    folder = write_lerobot_v3(tmp_path / "pusht", episodes([18, 20], size=96), codec="av1")
    model = train(folder, tmp_path / "run", "pixels_agent_pos")
    from agents import CotAgent

    info = CotAgent.load(model, device="cpu").dataset_info
    assert info["fps"] == 10.0 and info["obs_keys"] == BACK
    run_in_pusht(model, "pixels_agent_pos")


@pytest.mark.parametrize("obs_mode", ["keypoints", "pixels_agent_pos"])
def test_diffusion_policy_pusht_zarr_trains_an_agent_for_pusht(tmp_path: Path, obs_mode) -> None:
    path = write_dp_pusht_zarr(tmp_path / "pusht.zarr", episodes([18, 17], size=96, state_dim=5))
    model = train(path, tmp_path / "run", obs_mode)
    run_in_pusht(model, obs_mode)


def test_a_dataset_unlike_the_env_fails_before_training(tmp_path: Path, capsys) -> None:
    folder = write_lerobot_v3(tmp_path / "pusht", episodes([18], size=16), codec="h264")
    with pytest.raises(SystemExit) as exit_info:
        train(folder, tmp_path / "run", "pixels_agent_pos")
    assert exit_info.value.code == 2
    message = capsys.readouterr().err
    assert "not those pusht (pixels_agent_pos) observes" in message and "--obs-keys" in message
    wide = write_lerobot_v3(tmp_path / "wide", episodes([18], size=96, act_dim=3), codec="h264")
    with pytest.raises(SystemExit):
        train(wide, tmp_path / "run", "pixels_agent_pos")
    assert "have dim 3, the action space of pusht has dim 2" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_resume_reopens_the_dataset_with_its_keys(tmp_path: Path) -> None:
    path = write_dp_pusht_zarr(tmp_path / "pusht.zarr", episodes([18, 17], state_dim=5))
    out = tmp_path / "run"
    assert main(["train", "--task", "pusht", "--obs", "keypoints", "--dataset", str(path),
                 "--steps", "4", "--batch-size", "4", "--num-workers", "0", "--n-clusters", "2",
                 "--eval-episodes", "0", "--checkpoint-every", "2", "--no-progress",
                 "--out", str(out)]) == 0  # fmt: skip
    checkpoint = out / "checkpoints" / "model_2_steps.zip"
    record = json.loads((out / "train.json").read_text())
    assert record["dataset_options"]["obs_keys"] == ["keypoint+state[:2]=obs"]
    assert main(["train", "--resume", str(checkpoint), "--eval-episodes", "0",
                 "--no-progress"]) == 0  # fmt: skip
    from agents import CotAgent

    assert CotAgent.load(out / "model.zip", device="cpu").num_timesteps == 4

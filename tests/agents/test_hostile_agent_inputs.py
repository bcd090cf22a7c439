"""Hostile inputs to the agents: each raises a message naming what was wrong and what was
expected (issue 10, part 2). The env-side cases are in tests/cot_gym/test_hostile_env_inputs.py.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from agent_test_utils import make_agent, random_episodes

import agents
from agents import CotAgent, CotConfig, DiffusionConfig, TrainConfig
from agents.common.base_agent import BaseAgent
from agents.common.normalize import MinMaxNormalizer
from agents.common.predict_state import PredictState, check_predict_inputs
from agents.data import Demonstrations


@pytest.fixture(scope="module")
def agent() -> BaseAgent:
    return make_agent(CotAgent).learn(random_episodes(), 1, progress_bar=False)


@pytest.fixture(scope="module")
def archive(agent: BaseAgent, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return agent.save(tmp_path_factory.mktemp("archive") / "agent.zip")


# ---------------------------------------------------------------- settings, in the constructor
@pytest.mark.parametrize(
    ("config_cls", "settings", "message"),
    [
        (
            TrainConfig,
            {"max_grad_norm": 0.0},
            r"max_grad_norm must be a finite number > 0, got 0\.0",
        ),
        (
            TrainConfig,
            {"max_grad_norm": -1.0},
            r"max_grad_norm must be a finite number > 0, got -1",
        ),
        (CotConfig, {"n_clusters": 2.5}, r"n_clusters must be an integer >= 1 or None, got 2\.5"),
        (
            TrainConfig,
            {"learning_rate": "1e-3"},
            r"learning_rate must be a finite number > 0, got '1e-3' \(a str\)",
        ),
        (
            TrainConfig,
            {"learning_rate": float("nan")},
            r"learning_rate must be a finite number > 0, got nan",
        ),
        (
            TrainConfig,
            {"seed": -1},
            r"seed must be an integer in \[0, 4294967295\] or None, got -1",
        ),
        (TrainConfig, {"batch_size": 0}, r"batch_size must be an integer >= 1, got 0"),
        (
            TrainConfig,
            {"weight_decay": -0.1},
            r"weight_decay must be a finite number >= 0, got -0\.1",
        ),
        (
            TrainConfig,
            {"num_workers": "2"},
            r"num_workers must be an integer >= 0, got '2' \(a str\)",
        ),
        (TrainConfig, {"ema": "yes"}, r"ema must be True or False, got 'yes'"),
        (
            CotConfig,
            {"gamma": -1.0},
            r"gamma must be 'adaptive', a number >= 0 or float\('inf'\), got -1\.0",
        ),
        (
            CotConfig,
            {"gamma": "big"},
            r"gamma must be 'adaptive', a number >= 0 .*got 'big' \(a str\)",
        ),
        (
            CotConfig,
            {"assignment": "lapjv"},
            r"assignment must be one of \['scipy', 'pot'\], got 'lapjv'",
        ),
        (
            DiffusionConfig,
            {"num_train_timesteps": 0},
            r"num_train_timesteps must be an integer >= 1, got 0",
        ),
    ],
    ids=lambda v: next(iter(v)) if isinstance(v, dict) else None,
)
def test_bad_setting_is_refused_by_the_constructor(
    config_cls: type[TrainConfig], settings: dict[str, Any], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        config_cls(**settings)
    if config_cls is not DiffusionConfig:  # the agent refuses it before any learn()
        with pytest.raises(ValueError, match=message):
            CotAgent("MlpPolicy", **settings)


@pytest.mark.parametrize("device", ["bogus", 3.5])
def test_bad_device_is_refused_by_the_constructor(device: Any) -> None:
    with pytest.raises(ValueError, match=r"device must be 'auto', 'cpu', 'cuda', 'cuda:N' or"):
        CotAgent("MlpPolicy", device=device)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_a_gpu_is_refused_by_the_constructor() -> None:
    with pytest.raises(ValueError, match=r"device 'cuda' asks for CUDA, but torch sees no GPU"):
        CotAgent("MlpPolicy", device="cuda")


@pytest.mark.parametrize("policy", ["MlpPolicy", "UnetPolicy", "CnnUnetPolicy"])
def test_unknown_policy_kwargs_are_refused_by_the_constructor(policy: str) -> None:
    with pytest.raises(
        ValueError, match=rf"policy_kwargs \['hiden_dim'\] are not settings of {policy}"
    ):
        make_agent(CotAgent, policy, policy_kwargs={"hiden_dim": 8})


@pytest.mark.parametrize(
    ("policy", "kwargs", "match"),
    [
        ("UnetPolicy", {"preset": "huge"}, r"unknown U-Net preset 'huge'; choose one of"),
        ("UnetPolicy", {"obs_encoder_kwargs": {}}, r"obs_encoder_kwargs .* CnnUnetPolicy only"),
        ("CnnUnetPolicy", {"obs_encoder_kwargs": 3}, r"obs_encoder_kwargs must be a dict"),
    ],
)
def test_bad_network_settings_are_refused_by_the_constructor(policy, kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        CotAgent(policy, policy_kwargs=kwargs, verbose=0)


def test_numpy_numbers_are_numbers() -> None:
    agent = CotAgent("MlpPolicy", gamma=np.float32(2), learning_rate=np.float64(1e-3), seed=0)
    assert agent.config.gamma == 2.0 and type(agent.config.gamma) is float
    assert agent.coupling.gamma == 2.0


# ---------------------------------------------------------------- datasets
def _episode(obs: Any = None, actions: Any = None) -> dict[str, Any]:
    return {
        "observations": np.zeros((5, 3)) if obs is None else obs,
        "actions": np.zeros((5, 2)) if actions is None else actions,
    }


def _with_nan() -> list[dict[str, Any]]:
    bad = _episode(obs=np.zeros((5, 3)))
    bad["observations"][3, 1] = np.nan
    return [_episode(), bad]


DATASETS: dict[str, tuple[Callable[[], Any], str]] = {
    "episode-as-tuple": (
        lambda: [_episode(), (np.zeros((5, 3)), np.zeros((5, 2)))],
        r"episode 1 must be a dict with 'observations' and 'actions', got a tuple",
    ),
    "ragged-actions": (
        lambda: [_episode(obs=np.zeros((2, 3)), actions=[[1.0, 2.0], [3.0]])],
        r"episode 0: actions must be an array with one row per step \(all rows of one length\)",
    ),
    "string-actions": (
        lambda: [_episode(obs=np.zeros((2, 3)), actions=["left", "right"])],
        r"episode 0: actions must be a numeric array, got strings",
    ),
    "per-step-dict-observations": (
        lambda: [_episode(obs=[{"pos": np.zeros(2)}] * 5)],
        r"episode 0: observations must be an array or a dict of arrays, got a list of 5 dicts",
    ),
    "nan-names-episode-and-row": (
        _with_nan,
        r"episode 1: observation 'obs' must be finite .*got nan at row 3 \(index \(3, 1\)\)",
    ),
    "nan-action": (
        lambda: [_episode(actions=np.array([[0, 0], [0, 0], [np.inf, 0], [0, 0], [0, 0]]))],
        r"episode 0: actions must be finite .*got inf at row 2",
    ),
    "float64-beyond-float32": (
        lambda: [_episode(), _episode(obs=np.full((5, 3), 1e39))],
        r"episode 1: observation 'obs' must be finite \(no NaN or inf\) and within float32's "
        r"range .*got 1e\+39",
    ),
}


@pytest.mark.parametrize("case", list(DATASETS))
def test_bad_dataset_is_refused_naming_the_episode(case: str) -> None:
    make, message = DATASETS[case]
    with pytest.raises((TypeError, ValueError), match=message):
        Demonstrations.from_dataset(make())


@pytest.mark.parametrize("content", ["empty", "junk-hdf5"])
def test_unreadable_dataset_folder(tmp_path: Path, content: str) -> None:
    if content == "junk-hdf5":
        (tmp_path / "data").mkdir()
        (tmp_path / "data" / "main_data.hdf5").write_text("junk")
        (tmp_path / "data" / "metadata.json").write_text("{}")
    with pytest.raises(ValueError, match=r"is not a readable Minari dataset .*expected a folder"):
        Demonstrations.from_dataset(tmp_path)


def test_normaliser_fit_beyond_float32_is_refused() -> None:
    with pytest.raises(ValueError, match=r"normaliser scale must be finite and non-zero"):
        MinMaxNormalizer.fit(np.array([[-1e300], [1e300]]))


# ---------------------------------------------------------------- predict
PREDICT_INPUTS: dict[str, tuple[Any, str]] = {
    "batch-of-0": (
        np.zeros((0, 3), np.float32),
        r"observation 'obs' is a batch of 0 observations, shape \(0, 3\); expected at least one",
    ),
    "float64-beyond-float32": (
        np.full(3, 1e39),
        r"observation 'obs' must be finite \(no NaN or inf\) and within float32's range .*1e\+39",
    ),
    "nan": (np.array([0.0, np.nan, 0.0]), r"observation 'obs' must be finite .*got nan"),
    "strings": (np.array(["a", "b", "c"]), r"observation 'obs' must be a numeric array"),
    "list-of-dicts": (
        [{"obs": np.zeros(3)}, {"obs": np.zeros(3)}],
        r"observations must be an array or a dict of arrays, got a list of 2 dicts",
    ),
}


@pytest.mark.parametrize("case", list(PREDICT_INPUTS))
def test_bad_observation_to_predict(agent: BaseAgent, case: str) -> None:
    observation, message = PREDICT_INPUTS[case]
    with pytest.raises(ValueError, match=message):
        agent.predict(observation)


@pytest.mark.parametrize(
    ("state", "episode_start", "error", "message"),
    [
        (
            None,
            np.ones(3, bool),
            ValueError,
            r"episode_start must be one bool or 2 \(one per env\), got 3",
        ),
        (None, ["yes", "no"], ValueError, r"episode_start must be one bool or 2 .*dtype <U3"),
        ({"obs": 1}, None, TypeError, r"state must be None or the PredictState .*got a dict"),
        (PredictState.empty(3, 2), None, ValueError, r"state tracks 3 envs, the observation has 2"),
    ],
    ids=["episode-start-length", "episode-start-strings", "state-type", "state-n-envs"],
)
def test_bad_predict_state_or_episode_start(
    agent: BaseAgent, state: Any, episode_start: Any, error: type[Exception], message: str
) -> None:
    observations = np.zeros((2, *agent.obs_shapes["obs"]), np.float32)
    with pytest.raises(error, match=message):
        agent.predict(observations, state=state, episode_start=episode_start)


def test_good_predict_state_and_episode_start() -> None:
    state, starts = check_predict_inputs(None, True, n_envs=3)
    assert state is None and starts.tolist() == [True] * 3
    assert check_predict_inputs(None, None, n_envs=2)[1].tolist() == [False, False]


# ---------------------------------------------------------------- archives
def _rewrite(source: Path, target: Path, name: str, edit: Callable[[bytes], bytes]) -> Path:
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.namelist():
            data = old.read(item)
            new.writestr(item, edit(data) if item == name else data)
    return target


def _zero_scale(data: bytes) -> bytes:
    metadata = json.loads(data)
    metadata["obs_normalizers"]["obs"]["scale"][1] = 0.0
    return json.dumps(metadata).encode()


def _drop_key(data: bytes) -> bytes:
    metadata = json.loads(data)
    del metadata["action_normalizer"]
    return json.dumps(metadata).encode()


def _truncated(archive: Path, tmp: Path) -> Path:
    target = tmp / "truncated.zip"
    target.write_bytes(archive.read_bytes()[: archive.stat().st_size // 2])
    return target


ARCHIVES: dict[str, tuple[Callable[[Path, Path], Path], str]] = {
    "truncated": (
        _truncated,
        r"is not a readable agent archive: a truncated or corrupted zip",
    ),
    "not-a-zip": (
        lambda a, tmp: _write(tmp / "notes.zip", b"just text"),
        r"is not a readable agent archive: a truncated or corrupted zip",
    ),
    "invalid-json": (
        lambda a, tmp: _rewrite(a, tmp / "json.zip", "data.json", lambda d: d[:-5]),
        r"data\.json must be valid JSON, got a parse error",
    ),
    "scale-edited-to-0": (
        lambda a, tmp: _rewrite(a, tmp / "scale.zip", "data.json", _zero_scale),
        r"observation 'obs' normaliser scale must be finite and non-zero in float32, got 0\.0",
    ),
    "missing-field": (
        lambda a, tmp: _rewrite(a, tmp / "field.zip", "data.json", _drop_key),
        r"is not a complete agent archive: it lacks 'action_normalizer'",
    ),
    "corrupted-weights": (
        lambda a, tmp: _rewrite(a, tmp / "weights.zip", "policy.pth", lambda d: b"\x00" * len(d)),
        r"the weights file policy\.pth is corrupted and cannot be read",
    ),
    "folder": (lambda a, tmp: tmp, r"an agent archive must be a \.zip file, got the folder"),
}


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("case", list(ARCHIVES))
def test_bad_archive_is_named(archive: Path, tmp_path: Path, case: str) -> None:
    make, message = ARCHIVES[case]
    path = make(archive, tmp_path)
    with pytest.raises(ValueError, match=message) as info:
        agents.load(path, device="cpu")
    assert "weights_only" not in str(info.value)  # torch's advice does not apply


@pytest.mark.parametrize(
    "override", [{"policy_kwargs": {"hidden_dim": 64}}, {"horizon": 8}, {"ema": False}]
)
def test_load_overrides_that_change_the_network(archive: Path, override: dict) -> None:
    with pytest.raises(ValueError, match=rf"cannot override \['{next(iter(override))}'\]"):
        agents.load(archive, device="cpu", **override)


def test_load_overrides_that_keep_the_network(archive: Path) -> None:
    assert agents.load(archive, device="cpu", nfe=4, solver="rk4").nfe == 4

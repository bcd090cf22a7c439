"""save/load: one zip, bit-identical predictions, CUDA-saved weights on CPU, format versions."""

from __future__ import annotations

import json
import os
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from agent_test_utils import IMAGE_SIZE, make_agent, random_episodes

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent
from agents.common.save_util import save_archive

AGENTS = [CotAgent, DiffusionAgent]
POLICIES = ["MlpPolicy", "UnetPolicy", "CnnUnetPolicy"]


def trained(agent_cls: type[BaseAgent], policy: str) -> tuple[BaseAgent, dict[str, np.ndarray]]:
    """A tiny agent after 2 steps, and a batch of 3 observations it can act on."""
    images = policy == "CnnUnetPolicy"
    episodes = random_episodes(images=images)
    agent = make_agent(agent_cls, policy, batch_size=8)
    agent.learn(episodes, n_steps=2, progress_bar=False)
    rng = np.random.default_rng(5)
    obs = {"obs": rng.normal(size=(3, 3)).astype(np.float32)}
    if images:
        obs = {
            "image": rng.integers(0, 256, (3, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8),
            "state": obs["obs"],
        }
    return agent, obs


def rollout(agent: BaseAgent, obs: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
    """Five steps of batched per-step predict from a fresh state (several chunks)."""
    state, actions = None, []
    for t in range(5):
        action, state = agent.predict(
            {k: v + t if v.dtype != np.uint8 else v for k, v in obs.items()},
            state,
            episode_start=np.full(3, t == 0),
            deterministic=deterministic,
        )
        actions.append(action)
    return np.stack(actions)


@pytest.mark.parametrize("policy", POLICIES)
@pytest.mark.parametrize("agent_cls", AGENTS)
def test_load_gives_bit_identical_predictions(
    agent_cls: type[BaseAgent], policy: str, tmp_path: Path
) -> None:
    agent, obs = trained(agent_cls, policy)
    path = agent.save(tmp_path / "agent")
    assert path == tmp_path / "agent.zip"
    loaded = agent_cls.load(path, device="cpu")
    assert loaded.num_timesteps == agent.num_timesteps == 2
    assert loaded._config() == json.loads(json.dumps(agent._config()))  # tuples become lists
    # Stochastic predictions too: the predict generator's state travels with the agent.
    np.testing.assert_array_equal(rollout(loaded, obs, False), rollout(agent, obs, False))
    np.testing.assert_array_equal(rollout(loaded, obs, True), rollout(agent, obs, True))
    if agent_cls is CotAgent and policy == "CnnUnetPolicy":
        np.testing.assert_array_equal(loaded.image_pca.mean_, agent.image_pca.mean_)
        np.testing.assert_array_equal(loaded.discretizer.centroids_, agent.discretizer.centroids_)


def test_loaded_agent_trains_on_like_the_original(tmp_path: Path) -> None:
    episodes = random_episodes()
    agent = make_agent(CotAgent).learn(episodes, 2, progress_bar=False)
    loaded = CotAgent.load(agent.save(tmp_path / "a.zip"), device="cpu")
    for a in (agent, loaded):
        a.learn(episodes, 3, progress_bar=False)
    for p, q in zip(agent.policy.parameters(), loaded.policy.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_overrides_change_sampling_not_the_network(tmp_path: Path) -> None:
    agent, obs = trained(DiffusionAgent, "MlpPolicy")
    loaded = DiffusionAgent.load(agent.save(tmp_path / "a.zip"), device="cpu", nfe=2)
    assert loaded.nfe == 2
    loaded.predict(obs, deterministic=True)
    assert loaded.last_nfe == 2
    with pytest.raises(ValueError, match="holds a DiffusionAgent, not a CotAgent"):
        CotAgent.load(tmp_path / "a.zip")


def test_cuda_saved_weights_load_on_cpu(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    agent, obs = trained(CotAgent, "UnetPolicy")
    expected = rollout(agent, obs, True)
    # Tag every saved tensor as CUDA, byte for byte what torch.save writes on a GPU machine.
    with monkeypatch.context() as patch:
        patch.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
        path = agent.save(tmp_path / "cuda.zip")
    with zipfile.ZipFile(path) as archive:
        raw = archive.read("policy.pth")
    assert b"cuda:0" in raw
    if not torch.cuda.is_available():
        import io

        with pytest.raises(RuntimeError, match="CUDA"):
            torch.load(io.BytesIO(raw), weights_only=True)
    loaded = CotAgent.load(path, device="cpu")
    assert all(p.device.type == "cpu" for p in loaded.policy.parameters())
    np.testing.assert_array_equal(rollout(loaded, obs, True), expected)


def rewrite_metadata(path: Path, out: Path, **changes) -> Path:
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(out, "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "data.json":
                data = json.dumps({**json.loads(data), **changes}).encode()
            dst.writestr(name, data)
    return out


def test_unknown_format_version_is_refused_clearly(tmp_path: Path) -> None:
    agent, _ = trained(DiffusionAgent, "MlpPolicy")
    path = agent.save(tmp_path / "a.zip")
    future = rewrite_metadata(path, tmp_path / "future.zip", format_version=999)
    with pytest.raises(ValueError, match="format version 999; this cot-gym reads version 1"):
        DiffusionAgent.load(future)
    missing = tmp_path / "nothing.zip"
    with pytest.raises(FileNotFoundError, match="no agent archive"):
        DiffusionAgent.load(missing)
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as archive:
        archive.writestr("something.txt", "hello")
    with pytest.raises(ValueError, match="not a cot-gym agent archive"):
        DiffusionAgent.load(tmp_path / "other.zip")


def test_save_before_training_is_refused(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="nothing to save"):
        make_agent(CotAgent).save(tmp_path / "a.zip")


def test_save_is_atomic_and_keeps_normal_permissions(tmp_path: Path) -> None:
    path = save_archive(tmp_path / "a.zip", {"k": 1}, {"w": torch.zeros(2)})
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    # A save that fails half way leaves the earlier archive untouched and no temp file.
    before = path.read_bytes()
    with pytest.raises(TypeError):
        save_archive(path, {"k": object()}, {})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.zip"]

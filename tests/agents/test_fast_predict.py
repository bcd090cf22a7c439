"""The traced fixed-NFE sampler equals the eager path, and is rebuilt when it must be.

These are the TorchScript backend's tests (set explicitly: the CPU default ``"auto"`` takes
ONNX Runtime, tested in ``test_onnx_backend.py``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from agent_test_utils import IMAGE_SIZE, make_agent, random_episodes

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent
from agents.common.threads import predict_threads_for, torch_threads, warn_if_oversubscribed

OBS_DIM, ACT_DIM = 3, 2
#: Deployment loads the artifact with torch.jit, which torch marks deprecated.
jit_load = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")
SAMPLERS = [(CotAgent, "euler", 1), (CotAgent, "midpoint", 2), (DiffusionAgent, None, 3)]


def trained(
    agent_cls: type[BaseAgent], policy: str, solver: str | None, nfe: int | None
) -> BaseAgent:
    images = policy == "CnnUnetPolicy"
    agent = make_agent(
        agent_cls, policy, batch_size=8, nfe=nfe, **({"solver": solver} if solver else {})
    )
    agent.learn(random_episodes(images=images), n_steps=2, progress_bar=False)
    agent.predict_backend = "torchscript"
    return agent


def windows(agent: BaseAgent, n: int, seed: int = 0) -> dict[str, np.ndarray] | np.ndarray:
    """``n`` raw obs windows of the agent's shapes (dict when it has several keys)."""
    rng = np.random.default_rng(seed)
    out = {}
    for key, shape in agent.obs_shapes.items():
        full = (n, agent.n_obs_steps, *shape)
        if key in agent.image_keys:
            out[key] = rng.integers(0, 256, full, np.uint8)
        else:
            out[key] = rng.normal(size=full).astype(np.float32)
    return out if len(out) > 1 else out["obs"]


def chunked(agent: BaseAgent) -> BaseAgent:
    """Give the agent a chunk env's spaces, so `predict` maps windows to chunks."""
    agent.action_space = gym.spaces.Box(-np.inf, np.inf, (agent.horizon, ACT_DIM), np.float32)
    return agent


def eager_and_fast(agent: BaseAgent, obs, deterministic: bool = True) -> tuple:
    agent.fast_predict = False
    eager, _ = agent.predict(obs, deterministic=deterministic)
    eager_nfe = agent.last_nfe
    agent.fast_predict = True
    fast, _ = agent.predict(obs, deterministic=deterministic)
    return eager, fast, eager_nfe


@pytest.mark.parametrize("policy", ["MlpPolicy", "UnetPolicy"])
@pytest.mark.parametrize(("agent_cls", "solver", "nfe"), SAMPLERS)
def test_fast_path_equals_eager(agent_cls: type[BaseAgent], solver, nfe: int, policy: str) -> None:
    agent = chunked(trained(agent_cls, policy, solver, nfe))
    for batch in (1, 3):
        obs = windows(agent, batch)
        eager, fast, eager_nfe = eager_and_fast(agent, obs)
        np.testing.assert_allclose(fast, eager, rtol=0, atol=1e-5)
        assert agent.last_nfe == eager_nfe == nfe
    assert len(agent._traced_samplers) == 2  # one graph per batch size


def test_fast_path_equals_eager_with_images() -> None:
    agent = chunked(trained(CotAgent, "CnnUnetPolicy", "midpoint", 2))
    obs = windows(agent, 2)
    assert obs["image"].shape[-3:] == (IMAGE_SIZE, IMAGE_SIZE, 3)
    eager, fast, _ = eager_and_fast(agent, obs)
    np.testing.assert_allclose(fast, eager, rtol=0, atol=1e-5)


def test_new_weights_reach_the_frozen_image_graph() -> None:
    # Image policies run a frozen copy of the weights on the CPU: changed weights rebuild it,
    # and the copies of older weights (one per batch size) are dropped.
    agent = chunked(trained(CotAgent, "CnnUnetPolicy", "euler", 1))
    one, two = windows(agent, 1), windows(agent, 2, seed=1)
    agent.predict(two, deterministic=True)
    before, _ = agent.predict(one, deterministic=True)
    assert len(agent._traced_samplers) == 2
    with torch.no_grad():
        for parameter in agent.inference_model.parameters():
            parameter.mul_(0.5)
    eager, fast, _ = eager_and_fast(agent, one)
    np.testing.assert_allclose(fast, eager, rtol=0, atol=1e-5)
    assert not np.allclose(fast, before)
    assert len(agent._traced_samplers) == 1


def test_random_noise_stream_is_the_same_on_both_paths() -> None:
    first, second = (chunked(trained(CotAgent, "MlpPolicy", "euler", 1)) for _ in range(2))
    first.fast_predict = False
    obs = windows(first, 2)
    for _ in range(3):
        np.testing.assert_allclose(first.predict(obs)[0], second.predict(obs)[0], atol=1e-5)


def test_raw_observation_predict_uses_the_fast_path() -> None:
    agent = trained(CotAgent, "UnetPolicy", "midpoint", 2)
    obs = np.random.default_rng(0).normal(size=(2, OBS_DIM)).astype(np.float32)
    fast, _ = agent.predict(obs, deterministic=True)
    assert agent._traced_samplers
    agent.fast_predict = False
    np.testing.assert_allclose(fast, agent.predict(obs, deterministic=True)[0], atol=1e-5)


def test_changing_the_sampler_retraces() -> None:
    agent = chunked(trained(CotAgent, "MlpPolicy", "midpoint", 2))
    obs = windows(agent, 1)
    for solver, nfe in [("midpoint", 2), ("euler", 1), ("euler", 3), ("midpoint", 2)]:
        agent.solver, agent.nfe = solver, nfe
        eager, fast, _ = eager_and_fast(agent, obs)
        np.testing.assert_allclose(fast, eager, atol=1e-5)
        assert agent.last_nfe == nfe
    agent.solver = "dopri5"  # adaptive: no fixed graph, the eager path runs
    eager, fast, _ = eager_and_fast(agent, obs)
    np.testing.assert_array_equal(fast, eager)

    diffusion = chunked(trained(DiffusionAgent, "MlpPolicy", None, 2))
    for nfe in (2, 5):
        diffusion.nfe = nfe
        eager, fast, _ = eager_and_fast(diffusion, obs)
        np.testing.assert_allclose(fast, eager, atol=1e-5)


def test_new_weights_reach_the_fast_path(tmp_path: Path) -> None:
    agent = chunked(trained(CotAgent, "UnetPolicy", "euler", 1))
    obs = windows(agent, 1)
    before, _ = agent.predict(obs, deterministic=True)
    agent.learn(random_episodes(), n_steps=3, progress_bar=False)
    eager, fast, _ = eager_and_fast(agent, obs)
    np.testing.assert_allclose(fast, eager, atol=1e-5)
    assert not np.allclose(fast, before)

    agent.save(tmp_path / "a.zip")
    other = chunked(trained(CotAgent, "UnetPolicy", "euler", 1))
    other.predict(obs, deterministic=True)  # traces on the old weights
    other.policy.load_state_dict(agent.policy.state_dict())  # in place: shared by the graph
    other.ema.load_state_dict(agent.ema.state_dict())
    np.testing.assert_allclose(other.predict(obs, deterministic=True)[0], fast, atol=1e-5)
    loaded = chunked(CotAgent.load(tmp_path / "a.zip", device="cpu"))
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], fast, atol=1e-5)


# ---------------------------------------------------------------------------- export
@jit_load
@pytest.mark.parametrize(
    ("agent_cls", "policy"), [(CotAgent, "UnetPolicy"), (DiffusionAgent, "MlpPolicy")]
)
def test_export_matches_predict(agent_cls: type[BaseAgent], policy: str, tmp_path: Path) -> None:
    solver = "midpoint" if agent_cls is CotAgent else None
    agent = chunked(trained(agent_cls, policy, solver, 2))
    path = agent.export(tmp_path / "policy.pt")
    extra = {"policy.json": ""}
    exported = torch.jit.load(str(path), _extra_files=extra)
    meta = json.loads(extra["policy.json"])
    assert meta["nfe"] == 2 and meta["horizon"] == agent.horizon
    obs = windows(agent, 3)
    agent.fast_predict = False
    eager, _ = agent.predict(obs, deterministic=True)
    # Deterministic predict draws one noise row from the agent's seed, for every obs.
    seeded = exported({"obs": torch.as_tensor(obs[:1])}, seed=agent.seed)
    np.testing.assert_allclose(seeded[0].numpy(), eager[0], atol=1e-5)
    row = torch.randn(
        (1, agent.horizon, ACT_DIM), generator=torch.Generator().manual_seed(agent.seed)
    )
    given = exported({"obs": torch.as_tensor(obs)}, row.expand(3, -1, -1).contiguous())
    np.testing.assert_allclose(given.numpy(), eager, atol=1e-5)
    other = exported({"obs": torch.as_tensor(obs)}, torch.randn((3, agent.horizon, ACT_DIM)))
    assert not torch.allclose(other, given)


def test_export_refuses_an_adaptive_solver(tmp_path: Path) -> None:
    agent = trained(CotAgent, "MlpPolicy", "dopri5", None)
    with pytest.raises(ValueError, match="fixed-grid solver"):
        agent.export(tmp_path / "policy.pt")


@pytest.mark.parametrize("name", ["policy.txt", "policy", "policy.onnx.bak"])
def test_export_refuses_a_suffix_it_would_have_to_guess(name: str, tmp_path: Path) -> None:
    agent = trained(CotAgent, "MlpPolicy", "midpoint", 2)
    with pytest.raises(ValueError, match=r"export writes an \.onnx .* or \.pt .*policy"):
        agent.export(tmp_path / name)
    assert not any(tmp_path.iterdir())


def test_export_loads_in_a_fresh_process_without_the_package(tmp_path: Path) -> None:
    agent = chunked(trained(CotAgent, "CnnUnetPolicy", "euler", 1))
    path = agent.export(tmp_path / "policy.pt")
    obs = windows(agent, 1)
    np.savez(tmp_path / "obs.npz", **obs)
    expected, _ = agent.predict(obs, deterministic=True)
    script = textwrap.dedent(
        f"""
        import sys
        import numpy as np, torch
        obs = {{k: torch.as_tensor(v) for k, v in np.load({str(tmp_path / "obs.npz")!r}).items()}}
        policy = torch.jit.load({str(path)!r})
        chunk = policy(obs, seed={agent.seed})
        assert not any(m.split(".")[0] in ("agents", "cot_gym") for m in sys.modules), "imported"
        np.save({str(tmp_path / "chunk.npy")!r}, chunk.numpy())
        """
    )
    # Run from an empty folder with a clean path: the repository cannot be imported from.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run([sys.executable, "-I", "-c", script], check=True, cwd=tmp_path, env=env)
    np.testing.assert_allclose(np.load(tmp_path / "chunk.npy")[0], expected[0], atol=1e-5)


# ---------------------------------------------------------------------------- threads
def test_torch_threads_limits_and_restores() -> None:
    previous = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == previous
    with torch_threads(None):
        assert torch.get_num_threads() == previous


def test_oversubscription_warns_once(monkeypatch: pytest.MonkeyPatch) -> None:
    import agents.common.threads as threads

    monkeypatch.setattr(threads, "_warned", False)
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    monkeypatch.setattr(threads, "other_load", lambda: 2.0)
    with pytest.warns(RuntimeWarning, match="spin-waiting"):
        assert warn_if_oversubscribed(threads=2)
    assert warn_if_oversubscribed(threads=2)  # still true, no second warning
    assert not warn_if_oversubscribed(threads=1)
    monkeypatch.setattr(threads, "other_load", lambda: 0.0)
    assert not warn_if_oversubscribed(threads=2)


def test_auto_predict_threads_keep_torch_on_one_thread_and_scale_onnx_with_size(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import agents.common.threads as threads

    monkeypatch.setattr(threads, "available_cores", lambda: 4)
    monkeypatch.setattr(threads, "LARGE_NETWORK_PARAMS", 110)
    small, large = torch.nn.Linear(10, 9), torch.nn.Linear(10, 10)  # 99 and 110 parameters
    assert predict_threads_for("auto", large) == 1  # torch: one thread whatever the size
    assert predict_threads_for("auto", large, onnxruntime=True) == 4
    assert predict_threads_for("auto", small, onnxruntime=True) == 1
    assert predict_threads_for(3, large, onnxruntime=True) == 3
    assert predict_threads_for(None, small) is None
    for bad in (0, -1, 1.5, True, "fast"):
        with pytest.raises(ValueError, match=f"predict_threads must be .* got {bad!r}"):
            predict_threads_for(bad, small)


def test_predict_runs_torch_with_its_predict_threads_and_refuses_bad_ones() -> None:
    agent = chunked(trained(CotAgent, "MlpPolicy", "euler", 1))
    obs = windows(agent, 2)
    seen = []
    forward = agent.inference_model.forward

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return forward(*args, **kwargs)

    agent.fast_predict = False
    agent.inference_model.forward = spy
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        agent.predict(obs)  # the default, "auto": one torch thread
        agent.predict_threads = None
        agent.predict(obs)
        assert seen == [1, 2]
        agent.predict_threads = "all"
        with pytest.raises(ValueError, match="predict_threads must be 'auto', None or a"):
            agent.predict(obs)
    finally:
        torch.set_num_threads(previous)

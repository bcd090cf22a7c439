"""The ONNX Runtime fast path and the ``.onnx`` export equal the eager path."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from agent_test_utils import random_episodes
from test_fast_predict import chunked, trained, windows

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent
from agents.common.onnx_runtime import require_onnx

CASES = [
    (CotAgent, "MlpPolicy", "euler", 1),
    (CotAgent, "MlpPolicy", "midpoint", 2),
    (CotAgent, "UnetPolicy", "midpoint", 2),
    (DiffusionAgent, "UnetPolicy", None, 3),
    (CotAgent, "CnnUnetPolicy", "euler", 1),
]


def eager_and_onnx(agent: BaseAgent, obs, deterministic: bool = True) -> tuple:
    agent.fast_predict = False
    eager, _ = agent.predict(obs, deterministic=deterministic)
    agent.fast_predict, agent.predict_backend = True, "onnxruntime"
    fast, _ = agent.predict(obs, deterministic=deterministic)
    return eager, fast


@pytest.mark.parametrize(("agent_cls", "policy", "solver", "nfe"), CASES)
def test_onnxruntime_path_equals_eager(
    agent_cls: type[BaseAgent], policy: str, solver: str | None, nfe: int
) -> None:
    agent = chunked(trained(agent_cls, policy, solver, nfe))
    obs = windows(agent, 3)
    eager, fast = eager_and_onnx(agent, obs)
    np.testing.assert_allclose(fast, eager, atol=1e-5)
    assert agent.last_nfe == nfe
    assert agent._traced_samplers and all(key[2] == "onnxruntime" for key in agent._traced_samplers)


def test_the_cpu_default_is_onnxruntime_and_equals_eager() -> None:
    agent = chunked(trained(CotAgent, "UnetPolicy", "midpoint", 2))
    agent.predict_backend = "auto"
    assert agent.resolved_predict_backend == "onnxruntime"
    obs = windows(agent, 2)
    fast, _ = agent.predict(obs, deterministic=True)
    assert [key[2] for key in agent._traced_samplers] == ["onnxruntime"]
    np.testing.assert_array_equal(agent.predict(obs, deterministic=True)[0], fast)  # seeded
    agent.fast_predict = False
    np.testing.assert_allclose(fast, agent.predict(obs, deterministic=True)[0], atol=1e-5)


def test_auto_settles_on_torchscript_when_onnx_strays(monkeypatch) -> None:
    import agents.common.prediction as prediction

    monkeypatch.setattr(prediction, "_agrees", lambda *args: False)
    agent = chunked(trained(CotAgent, "MlpPolicy", "midpoint", 2))
    agent.predict_backend = "auto"
    obs = windows(agent, 2)
    with pytest.warns(RuntimeWarning, match="using TorchScript"):
        fast, _ = agent.predict(obs, deterministic=True)
    assert agent.resolved_predict_backend == "torchscript"
    assert [key[2] for key in agent._traced_samplers] == ["torchscript"]
    agent.fast_predict = False
    np.testing.assert_allclose(fast, agent.predict(obs, deterministic=True)[0], atol=1e-5)


def test_one_session_serves_every_batch_size_and_sampler_changes_replace_it() -> None:
    agent = chunked(trained(CotAgent, "UnetPolicy", "midpoint", 2))
    for n in (1, 3):
        eager, fast = eager_and_onnx(agent, windows(agent, n, seed=n))
        np.testing.assert_allclose(fast, eager, atol=1e-5)
    onnx_keys = [k for k in agent._traced_samplers if k[2] == "onnxruntime"]
    assert len(onnx_keys) == 1
    agent.solver, agent.nfe = "euler", 1
    eager, fast = eager_and_onnx(agent, windows(agent, 2))
    np.testing.assert_allclose(fast, eager, atol=1e-5)
    assert [k[0] for k in agent._traced_samplers if k[2] == "onnxruntime"] == [("euler", 1)]


@pytest.mark.parametrize("float64_first", [False, True])
@pytest.mark.parametrize("policy", ["MlpPolicy", "CnnUnetPolicy"])
def test_windows_of_another_dtype_give_the_same_chunks(policy: str, float64_first: bool) -> None:
    # The session's inputs are typed by the windows it was built from (float32 or float64
    # state, uint8 images): windows of another dtype are cast on the way in, not refused.
    agent = chunked(trained(CotAgent, policy, "euler", 1))
    agent.predict_backend = "onnxruntime"
    obs = windows(agent, 2)
    as_float64 = (
        {k: v.astype(np.float64) for k, v in obs.items()}
        if isinstance(obs, dict)
        else obs.astype(np.float64)
    )
    first, second = (as_float64, obs) if float64_first else (obs, as_float64)
    expected, _ = agent.predict(first, deterministic=True)
    got, _ = agent.predict(second, deterministic=True)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)


def test_random_noise_stream_is_the_same_on_both_paths() -> None:
    first = chunked(trained(CotAgent, "MlpPolicy", "midpoint", 2))
    second = chunked(trained(CotAgent, "MlpPolicy", "midpoint", 2))
    obs = windows(first, 2)
    first.fast_predict = False
    second.predict_backend = "onnxruntime"
    for _ in range(2):
        np.testing.assert_allclose(first.predict(obs)[0], second.predict(obs)[0], atol=1e-5)


def test_new_weights_reach_the_session() -> None:
    agent = chunked(trained(CotAgent, "UnetPolicy", "euler", 1))
    agent.predict_backend = "onnxruntime"
    obs = windows(agent, 1)
    before, _ = agent.predict(obs, deterministic=True)
    agent.learn(random_episodes(), n_steps=3, progress_bar=False)
    eager, fast = eager_and_onnx(agent, obs)
    np.testing.assert_allclose(fast, eager, atol=1e-5)
    assert not np.allclose(fast, before)

    other = chunked(trained(CotAgent, "UnetPolicy", "euler", 1))
    other.predict_backend = "onnxruntime"
    other.predict(obs, deterministic=True)  # a session on the old weights
    other.ema.load_state_dict(agent.ema.state_dict())  # in place
    np.testing.assert_allclose(other.predict(obs, deterministic=True)[0], fast, atol=1e-5)


def test_an_unknown_backend_is_refused() -> None:
    agent = chunked(trained(CotAgent, "MlpPolicy", "euler", 1))
    agent.predict_backend = "tensorrt"
    with pytest.raises(ValueError, match="predict_backend must be one of"):
        agent.predict(windows(agent, 1))


def test_a_missing_runtime_names_it_and_auto_runs_torchscript(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(ImportError, match=r"needs onnxruntime: pip install onnx onnxruntime"):
        require_onnx()
    agent = chunked(trained(CotAgent, "MlpPolicy", "euler", 1))
    agent.predict_backend = "auto"
    assert agent.resolved_predict_backend == "torchscript"


@pytest.mark.parametrize(
    ("agent_cls", "policy"), [(CotAgent, "UnetPolicy"), (DiffusionAgent, "MlpPolicy")]
)
def test_onnx_export_matches_predict_at_any_batch(
    agent_cls: type[BaseAgent], policy: str, tmp_path: Path
) -> None:
    solver = "midpoint" if agent_cls is CotAgent else None
    agent = chunked(trained(agent_cls, policy, solver, 2))
    path = agent.export(tmp_path / "policy.onnx")
    assert [p.name for p in tmp_path.iterdir()] == ["policy.onnx"]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = json.loads(session.get_modelmeta().custom_metadata_map["policy.json"])
    assert meta["nfe"] == 2 and meta["horizon"] == agent.horizon
    assert [i.name for i in session.get_inputs()] == ["obs.obs", "noise"]
    agent.fast_predict = False
    for n in (1, 4):  # exported at batch 1: the batch axis is dynamic
        obs = windows(agent, n, seed=n)
        noise = np.random.default_rng(n).normal(size=(n, agent.horizon, 2)).astype(np.float32)
        (chunks,) = session.run(["chunks"], {"obs.obs": obs, "noise": noise})
        agent._predict_rng.manual_seed(n)
        expected, _ = agent.predict(obs)
        # predict's own noise, redrawn from the same generator state for the artifact:
        agent._predict_rng.manual_seed(n)
        drawn = agent._initial_noise(n, deterministic=False).numpy()
        (again,) = session.run(["chunks"], {"obs.obs": obs, "noise": drawn})
        np.testing.assert_allclose(again, expected, atol=1e-5)
        assert chunks.shape == (n, agent.horizon, 2) and not np.allclose(chunks, again)


def test_onnx_export_runs_with_onnxruntime_alone(tmp_path: Path) -> None:
    agent = chunked(trained(CotAgent, "CnnUnetPolicy", "euler", 1))
    path = agent.export(tmp_path / "policy.onnx")
    obs = windows(agent, 1)
    expected, _ = agent.predict(obs, deterministic=True)
    noise = agent._initial_noise(1, deterministic=True).numpy()
    np.savez(tmp_path / "inputs.npz", noise=noise, **{f"obs.{k}": v for k, v in obs.items()})
    script = textwrap.dedent(
        f"""
        import sys
        sys.modules["torch"] = None  # importing torch would fail: the artifact must not need it
        import numpy as np, onnxruntime as ort
        feed = dict(np.load({str(tmp_path / "inputs.npz")!r}))
        session = ort.InferenceSession({str(path)!r}, providers=["CPUExecutionProvider"])
        (chunk,) = session.run(["chunks"], feed)
        assert not any(m.split(".")[0] in ("agents", "cot_gym") for m in sys.modules), "imported"
        np.save({str(tmp_path / "chunk.npy")!r}, chunk)
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run([sys.executable, "-I", "-c", script], check=True, cwd=tmp_path, env=env)
    np.testing.assert_allclose(np.load(tmp_path / "chunk.npy"), expected, atol=1e-5)


def test_auto_threads_give_a_large_network_every_core_without_spinning(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import agents.common.threads as threads

    agent = chunked(trained(CotAgent, "MlpPolicy", "euler", 1))
    agent.predict_backend = "onnxruntime"
    obs = windows(agent, 1)

    def session_options():
        agent.predict(obs)
        (fast,) = agent._traced_samplers.values()
        return fast.graph.session.get_session_options()

    monkeypatch.setattr(threads, "available_cores", lambda: 3)
    small = session_options()
    assert small.intra_op_num_threads == 1
    monkeypatch.setattr(threads, "LARGE_NETWORK_PARAMS", 1)  # now the MLP counts as large
    large = session_options()  # a new thread count rebuilds the session
    assert large.intra_op_num_threads == 3
    assert large.get_session_config_entry("session.intra_op.allow_spinning") == "0"

"""Training-time prefix conditioning: an agent trained with ``prefix_rows`` continues the
rows it is given, keeps them exactly, saves and loads them, and runs as ``join="prefix"``."""

import json

import numpy as np
import pytest
import torch

from agents import CotAgent, DiffusionAgent
from cot_gym.wrappers import AsyncExecution, SimulatedRuntime

H, TO, PREFIX = 8, 2, 4


def ramp_episodes(n: int = 400, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Episodes whose actions are straight lines of random offset and slope, whatever the
    (constant) observation: a chunk is a guess of the line until two rows are known, which
    then determine it."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n):
        offset, slope = rng.uniform(-1, 1, 2)
        steps = np.arange(H + TO)
        actions = (offset + slope * 0.2 * steps)[:, None].astype(np.float32)
        episodes.append({"observations": np.zeros((len(steps) + 1, 1), np.float32),
                         "actions": actions})  # fmt: skip
    return episodes


MLP_KWARGS = {"hidden_dim": 128, "n_blocks": 2, "time_embed_dim": 16}


def trained(cls, policy="MlpPolicy", policy_kwargs=MLP_KWARGS, n_steps=1000, **settings):
    agent = cls(
        policy, horizon=H, n_obs_steps=TO, n_action_steps=2, batch_size=128,
        learning_rate=2e-3, device="cpu", seed=0, verbose=0, prefix_rows=PREFIX,
        policy_kwargs=policy_kwargs, **settings,
    )  # fmt: skip
    return agent.learn(ramp_episodes(), n_steps=n_steps, progress_bar=False)


@pytest.fixture(scope="module")
def flow_agent():
    return trained(CotAgent, coupling="independent", solver="midpoint", nfe=4)


def continuation_errors(agent, n_known: int = 3) -> tuple[float, float]:
    """Mean error on the unknown rows of 64 held-out lines, given their first rows and not."""
    rng = np.random.default_rng(1)
    offsets, slopes = rng.uniform(-0.8, 0.8, (2, 64))
    lines = (offsets[:, None] + slopes[:, None] * 0.2 * np.arange(H))[..., None]
    windows = np.zeros((64, TO, 1), np.float32)
    continued = agent.predict_prefixed(windows, lines, n_known=n_known)
    free = agent.predict_chunks(windows)
    np.testing.assert_array_equal(continued[:, :n_known], lines[:, :n_known].astype(np.float32))

    def error(chunks):
        return float(np.abs(chunks[:, n_known:] - lines[:, n_known:]).mean())

    return error(continued), error(free)


def test_a_prefix_trained_flow_continues_the_rows_it_is_given(flow_agent):
    given, free = continuation_errors(flow_agent)
    # Without the prefix any line is as likely; with it, the line is known.
    assert given < 0.3 * free, (given, free)


def test_a_prefix_trained_unet_continues_the_rows_it_is_given():
    # The U-Net takes the known-row mask as an input channel (agents/policies.py).
    unet = {"preset": "tiny", "down_dims": (16, 32)}
    agent = trained(CotAgent, "UnetPolicy", unet, n_steps=700, coupling="independent",
                    solver="midpoint", nfe=4)  # fmt: skip
    given, free = continuation_errors(agent)
    assert given < 0.5 * free, (given, free)


def test_prefixed_prediction_checks_its_inputs(flow_agent):
    window = np.zeros((TO, 1), np.float32)
    prefix = np.zeros((H, 1), np.float32)
    with pytest.raises(ValueError, match=r"n_known must be ints in \[0, prefix_rows = 4\]"):
        flow_agent.predict_prefixed(window, prefix, n_known=PREFIX + 1)
    with pytest.raises(ValueError, match=r"prefix must be \(horizon, A\)"):
        flow_agent.predict_prefixed(window, np.zeros((H, 2)), n_known=1)
    with pytest.raises(ValueError, match="prefix must be finite"):
        flow_agent.predict_prefixed(window, np.full((H, 1), np.nan), n_known=1)
    plain = CotAgent("MlpPolicy", horizon=H, n_obs_steps=TO, n_action_steps=2, device="cpu",
                     verbose=0, policy_kwargs={"hidden_dim": 16, "n_blocks": 1})  # fmt: skip
    plain.learn(ramp_episodes(4), n_steps=1, progress_bar=False)
    with pytest.raises(ValueError, match="trained with prefix_rows > 0"):
        plain.predict_prefixed(window, prefix, n_known=1)
    with pytest.raises(ValueError, match="prefix_rows must be < horizon"):
        CotAgent("MlpPolicy", horizon=H, n_action_steps=2, prefix_rows=H)


def test_a_saved_prefix_agent_continues_alike_after_load(flow_agent, tmp_path):
    window, prefix = np.zeros((TO, 1), np.float32), np.linspace(0, 1, H)[:, None]
    before = flow_agent.predict_prefixed(window, prefix, 2, deterministic=True)
    loaded = CotAgent.load(flow_agent.save(tmp_path / "prefix.zip"), device="cpu")
    assert loaded.prefix_rows == PREFIX
    np.testing.assert_array_equal(loaded.predict_prefixed(window, prefix, 2, True), before)


def test_prefix_trained_diffusion_policy_continues_the_rows_it_is_given():
    given, free = continuation_errors(trained(DiffusionAgent, nfe=10))
    assert given < 0.5 * free, (given, free)


def test_join_prefix_gives_the_frozen_rows_to_the_policy(flow_agent):
    calls = []

    class Recording:
        horizon, n_obs_steps, n_action_steps = H, TO, 2
        prefix_rows = PREFIX

        def predict_chunks(self, windows, deterministic=False):
            return flow_agent.predict_chunks(windows, deterministic)

        def predict_prefixed(self, windows, prefix, n_known, deterministic=False):
            calls.append((prefix.copy(), n_known.copy()))
            return flow_agent.predict_prefixed(windows, prefix, n_known, deterministic)

    delay = 2
    runtime = SimulatedRuntime(Recording(), delay, AsyncExecution(join="prefix"))
    state, executed = None, []
    for t in range(12):
        action, state = runtime.predict(np.zeros((1, 1), np.float32), state, np.array([t == 0]))
        executed.append(action[0])
    assert calls and all(n.tolist() == [TO - 1 + delay] for _, n in calls)
    with pytest.raises(ValueError, match="prefix_rows > 0"):
        plain = Recording()
        plain.prefix_rows = 0
        SimulatedRuntime(plain, 1, AsyncExecution(join="prefix"))


@pytest.mark.parametrize("backend", ["torchscript", "onnxruntime"])
@pytest.mark.parametrize("cls", [CotAgent, DiffusionAgent])
def test_prefixed_prediction_on_the_fast_path_equals_the_eager_one(cls, backend, flow_agent):
    """``predict_prefixed`` runs on the agent's fast path (a graph of its own, built once)
    with the eager sampler's chunks, and the prefix join's mix of plain and prefixed
    requests keeps both graphs instead of rebuilding one at every episode."""
    agent = flow_agent if cls is CotAgent else trained(DiffusionAgent, nfe=4)
    rng = np.random.default_rng(2)
    windows = rng.normal(size=(5, TO, 1)).astype(np.float32)
    prefix = rng.uniform(-1, 1, (5, H, 1)).astype(np.float32)
    n_known = np.array([0, 1, 2, 3, 4])
    agent.fast_predict = False
    eager = agent.predict_prefixed(windows, prefix, n_known, deterministic=True)
    agent.fast_predict, agent.predict_backend = True, backend
    try:
        fast = agent.predict_prefixed(windows, prefix, n_known, deterministic=True)
        np.testing.assert_allclose(fast, eager, atol=1e-5)
        np.testing.assert_array_equal(fast[1, :1], prefix[1, :1])
        graphs = dict(agent._traced_samplers)
        assert any("prefixed" in key[0] for key in graphs)
        for _ in range(2):
            agent.predict_chunks(windows, deterministic=True)
            agent.predict_prefixed(windows, prefix, n_known, deterministic=True)
        kept = {k: v for k, v in agent._traced_samplers.items() if k in graphs}
        assert all(kept[k] is graphs[k] for k in graphs)
    finally:
        agent.predict_backend = "auto"


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")
@pytest.mark.parametrize("suffix", [".onnx", ".pt"])
def test_an_exported_prefixed_policy_continues_the_prefix_as_predict_does(
    flow_agent, suffix, tmp_path
):
    path = flow_agent.export(tmp_path / f"policy{suffix}", prefixed=True)
    rng = np.random.default_rng(3)
    windows = rng.normal(size=(4, TO, 1)).astype(np.float32)
    prefix = rng.uniform(-1, 1, (4, H, 1)).astype(np.float32)
    n_known = np.array([0, 1, 3, 4])
    expected = flow_agent.predict_prefixed(windows, prefix, n_known, deterministic=True)
    noise = flow_agent._initial_noise(4, deterministic=True).numpy()
    if suffix == ".onnx":
        ort = pytest.importorskip("onnxruntime")
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        meta = json.loads(session.get_modelmeta().custom_metadata_map["policy.json"])
        assert [i.name for i in session.get_inputs()] == ["obs.obs", "noise", "prefix", "n_known"]
        feed = {"obs.obs": windows, "noise": noise, "prefix": prefix, "n_known": n_known}
        (chunks,) = session.run(["chunks"], feed)
    else:
        extra = {"policy.json": ""}
        policy = torch.jit.load(str(path), _extra_files=extra)
        meta = json.loads(extra["policy.json"])
        args = ({"obs": torch.as_tensor(windows)}, torch.as_tensor(prefix),
                torch.as_tensor(n_known))  # fmt: skip
        chunks = policy(*args, torch.as_tensor(noise)).numpy()
        # Without noise: one seeded draw, the same whichever way it is asked for.
        seeded = policy(*args, seed=5).numpy()
        drawn = torch.randn((4, H, 1), generator=torch.Generator().manual_seed(5))
        np.testing.assert_allclose(seeded, policy(*args, drawn).numpy(), atol=1e-6)
    assert (meta["prefixed"], meta["prefix_rows"]) == (True, PREFIX)
    np.testing.assert_allclose(chunks, expected, atol=1e-5)
    for row, k in enumerate(n_known):  # the known rows exactly as given
        np.testing.assert_array_equal(chunks[row, :k], prefix[row, :k])


def test_a_prefixed_export_needs_a_prefix_trained_agent(tmp_path):
    plain = CotAgent("MlpPolicy", horizon=H, n_obs_steps=TO, n_action_steps=2, device="cpu",
                     verbose=0, policy_kwargs={"hidden_dim": 16, "n_blocks": 1})  # fmt: skip
    plain.learn(ramp_episodes(4), n_steps=1, progress_bar=False)
    for suffix in (".onnx", ".pt"):
        with pytest.raises(ValueError, match=r"prefixed export needs .* prefix_rows > 0"):
            plain.export(tmp_path / f"policy{suffix}", prefixed=True)
    assert not any(tmp_path.iterdir())


def test_balanced_weighting_gives_every_row_the_weight_of_training_without_a_prefix():
    from agents.prefix import draw_known, known_rows, masked_mse, row_weights

    horizon, rows = 16, 9
    weights = row_weights("balanced", horizon, rows)
    # Over k uniform in 0..P, each row's expected weight (free * weight) is 1, as when every
    # row is free; uniform weighting leaves row j free only with P(k <= j).
    p_free = np.array([(min(j, rows) + 1) / (rows + 1) for j in range(horizon)])
    np.testing.assert_allclose(p_free * weights.numpy(), 1.0, rtol=1e-6)
    assert row_weights("uniform", horizon, rows) is None
    with pytest.raises(ValueError, match="prefix weighting must be one of"):
        row_weights("inverse", horizon, rows)
    # An error on row 0 alone: balanced weighting counts it (P + 1) times as much.
    known = known_rows(torch.as_tensor(draw_known(np.random.default_rng(0), 1, 0)), horizon)
    target, prediction = torch.zeros(1, horizon, 1), torch.zeros(1, horizon, 1)
    prediction[0, 0] = 1.0
    plain, balanced = (
        masked_mse(prediction, target, known),
        masked_mse(prediction, target, known, weights),
    )
    assert balanced / plain == pytest.approx(horizon * (rows + 1) / weights.sum().item())


def test_a_uniform_prefix_agent_continues_its_prefix_and_keeps_the_setting(tmp_path):
    assert CotAgent("MlpPolicy", horizon=H, n_action_steps=2).config.prefix_weighting == (
        "balanced"
    )
    agent = trained(CotAgent, coupling="independent", solver="midpoint", nfe=4,
                    prefix_weighting="uniform")  # fmt: skip
    given, free = continuation_errors(agent)
    assert given < 0.3 * free, (given, free)
    loaded = CotAgent.load(agent.save(tmp_path / "uniform.zip"), device="cpu")
    assert loaded.config.prefix_weighting == "uniform"
    with pytest.raises(ValueError, match="prefix_weighting must be one of"):
        CotAgent("MlpPolicy", horizon=H, n_action_steps=2, prefix_weighting="rows")


@pytest.mark.parametrize("cls", [CotAgent, DiffusionAgent])
def test_the_training_loss_uses_the_agents_prefix_weighting(cls, monkeypatch):
    import agents.cot_agent
    import agents.diffusion_agent
    from agents.prefix import masked_mse

    seen = []

    def recording(prediction, target, known, weights=None):
        seen.append(weights)
        return masked_mse(prediction, target, known, weights)

    module = agents.cot_agent if cls is CotAgent else agents.diffusion_agent
    monkeypatch.setattr(module, "masked_mse", recording)
    for weighting in ("uniform", "balanced"):
        agent = cls("MlpPolicy", horizon=H, n_obs_steps=TO, n_action_steps=2, batch_size=8,
                    device="cpu", verbose=0, prefix_rows=PREFIX, prefix_weighting=weighting,
                    policy_kwargs={"hidden_dim": 16, "n_blocks": 1})  # fmt: skip
        agent.learn(ramp_episodes(4), n_steps=1, progress_bar=False)
    assert seen[0] is None
    np.testing.assert_allclose(seen[-1].numpy(), [5, 2.5, 5 / 3, 1.25, 1, 1, 1, 1])


def test_a_prefix_agent_of_the_count_embedding_design_is_refused_by_name(flow_agent, tmp_path):
    # Its weights cannot run on the mask-channel network: say so, not "damaged".
    from agents.common.save_util import load_archive, save_archive

    metadata, states = load_archive(flow_agent.save(tmp_path / "new.zip"), device="cpu")
    metadata.pop("format_version")
    states["policy"]["prefix_embedding.weight"] = torch.zeros(PREFIX + 1, 16)
    old = save_archive(tmp_path / "old.zip", metadata, states)
    with pytest.raises(ValueError, match=r"earlier cot-gym.*train it again"):
        CotAgent.load(old, device="cpu")

"""CotAgent on the 2-D toy setting (horizon=1, one observation per sample)."""

import gymnasium as gym
import numpy as np
import ot
import pytest
from sklearn.datasets import make_moons

from agents import CotAgent

TOY = dict(horizon=1, n_obs_steps=1, n_action_steps=1, learning_rate=1e-3, verbose=0)


@pytest.fixture(scope="module")
def moons():
    x, y = make_moons(4000, noise=0.05, random_state=0)
    return {"observations": y[:, None].astype(np.float32), "actions": x.astype(np.float32)}


def trained(moons, coupling, n_steps=60, **kwargs):
    agent = CotAgent("MlpPolicy", coupling=coupling, seed=0, batch_size=128, **TOY, **kwargs)
    return agent.learn([moons], n_steps=n_steps, progress_bar=False)


def w2(samples, reference):
    weights = np.full(len(samples), 1 / len(samples))
    return ot.emd2(
        weights, np.full(len(reference), 1 / len(reference)), ot.dist(samples, reference)
    )


def test_cot_at_one_step_is_far_better_than_independent(moons):
    """The method's promise on the paper's toy: after the same budget, 1-step COT samples
    match each moon while 1-step I-CFM collapses towards the conditional mean."""
    results = {}
    for name in ("independent", "cot"):
        agent = trained(moons, name, n_steps=400, solver="euler", nfe=1)
        scores = []
        for label in (0, 1):
            obs = np.full((500, 1), label, np.float32)
            actions, _ = agent.predict(obs)  # stochastic: 500 different noise draws
            scores.append(w2(actions, moons["actions"][moons["observations"][:, 0] == label]))
        results[name] = np.mean(scores)
    assert results["cot"] < 0.5 * results["independent"]


def test_predict_shapes_batched_and_unbatched(moons):
    agent = trained(moons, "cot")
    action, _ = agent.predict(np.array([1.0], np.float32))
    assert action.shape == (2,)
    actions, _ = agent.predict(np.zeros((7, 1), np.float32))
    assert actions.shape == (7, 2)


def test_deterministic_predict_repeats_and_stochastic_varies(moons):
    agent = trained(moons, "cot")
    obs = np.zeros((4, 1), np.float32)
    a, _ = agent.predict(obs, deterministic=True)
    b, _ = agent.predict(obs, deterministic=True)
    c, _ = agent.predict(obs)
    d, _ = agent.predict(obs)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(c, d)


def test_solver_and_nfe_are_read_at_every_predict(moons):
    agent = trained(moons, "cot")
    obs = np.zeros((3, 1), np.float32)
    for solver, nfe in [("euler", 1), ("midpoint", 4), ("rk4", 8)]:
        agent.solver, agent.nfe = solver, nfe
        agent.predict(obs)
        assert agent.last_nfe == nfe
    agent.solver, agent.nfe = "midpoint", 3
    with pytest.raises(ValueError, match="positive multiple of 2"):
        agent.predict(obs)


def test_save_load_reproduces_predictions_exactly(moons, tmp_path):
    agent = trained(moons, "cot")
    obs = np.linspace(0, 1, 16, dtype=np.float32)[:, None]
    path = agent.save(tmp_path / "agent")
    assert path.name == "agent.zip"
    loaded = CotAgent.load(path, device="cpu")
    np.testing.assert_array_equal(
        agent.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]
    )
    # Stochastic prediction continues from the same generator state too.
    np.testing.assert_array_equal(agent.predict(obs)[0], loaded.predict(obs)[0])
    assert loaded.coupling_name == "cot" and loaded.num_timesteps == agent.num_timesteps


def test_seeded_learning_is_reproducible(moons):
    a = trained(moons, "cot", n_steps=20)
    b = trained(moons, "cot", n_steps=20)
    for pa, pb in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        assert (pa == pb).all()


def test_one_cluster_trains_exactly_like_ot(moons):
    ot_agent = trained(moons, "ot", n_steps=15)
    k1_agent = trained(moons, "cot", n_steps=15, n_clusters=1)
    for pa, pb in zip(ot_agent.policy.parameters(), k1_agent.policy.parameters(), strict=True):
        assert (pa == pb).all()


def test_bad_inputs_raise_clear_errors(moons):
    with pytest.raises(ValueError, match="unknown coupling 'sinkhorn'"):
        CotAgent("MlpPolicy", coupling="sinkhorn")
    with pytest.raises(ValueError, match="unknown solver 'heun'"):
        CotAgent("MlpPolicy", solver="heun")
    with pytest.raises(ValueError, match="unknown policy 'CnnPolicy'"):
        CotAgent("CnnPolicy")
    with pytest.raises(ValueError, match="positive multiple of 2"):
        CotAgent("MlpPolicy", solver="midpoint", nfe=1)

    agent = CotAgent("MlpPolicy", seed=0, **TOY)
    with pytest.raises(ValueError, match="no episodes"):
        agent.learn([], n_steps=1)
    bad = {**moons, "actions": moons["actions"].copy()}
    bad["actions"][17, 1] = np.nan
    with pytest.raises(ValueError, match=r"episode 0: actions must be finite .*got nan at row 17"):
        agent.learn([bad], n_steps=1)
    with pytest.raises(ValueError, match="has 10 rows for 4000 actions"):
        agent.learn(
            [{"observations": moons["observations"][:10], "actions": moons["actions"]}], n_steps=1
        )

    three_d = gym.spaces.Box(-1, 1, (3,), np.float32)
    mismatched = CotAgent("MlpPolicy", action_space=three_d, **TOY)
    with pytest.raises(ValueError, match="dataset actions have dim 2, the agent expects 3"):
        mismatched.learn([moons], n_steps=1)

    trained_agent = trained(moons, "cot", n_steps=2)
    with pytest.raises(ValueError, match=r"shape \(2,\); expected \(1,\)"):
        trained_agent.predict(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="NaN or inf"):
        trained_agent.predict(np.array([np.nan], np.float32))
    with pytest.raises(RuntimeError, match="call learn"):
        CotAgent("MlpPolicy", **TOY).predict(np.zeros(1, np.float32))


def test_time_beta_draws_the_flow_times_from_that_beta_and_survives_save(
    moons, tmp_path, monkeypatch
):
    from agents.flow.batches import FlowBatchBuilder

    seen: list[np.ndarray] = []
    build = FlowBatchBuilder.__call__

    def recording(self, rng):
        batch = build(self, rng)
        seen.append(batch["t"])
        return batch

    monkeypatch.setattr(FlowBatchBuilder, "__call__", recording)
    for time_beta in ((1, 3), None):
        agent = CotAgent(
            "MlpPolicy", coupling="independent", seed=0, batch_size=2000, time_beta=time_beta,
            **TOY,
        )  # fmt: skip
        agent.learn([moons], n_steps=1, progress_bar=False)
    t_beta, t_uniform = seen
    # Beta(1, 3) has mean 1/4 and puts 58 % of its mass below 0.25; uniform 1/2 and 25 %.
    assert abs(t_beta.mean() - 0.25) < 0.03 and abs(t_uniform.mean() - 0.5) < 0.03
    assert (t_beta < 0.25).mean() > 0.5 > (t_uniform < 0.25).mean()
    saved = CotAgent("MlpPolicy", seed=0, time_beta=[1, 3], **TOY).learn(
        [moons], n_steps=1, progress_bar=False
    )
    loaded = CotAgent.load(saved.save(tmp_path / "agent"), device="cpu")
    assert loaded.config.time_beta == (1.0, 3.0)


@pytest.mark.parametrize(
    ("time_beta", "message"),
    [((0, 1), r"time_beta\[0\] must be a finite number > 0, got 0"),
     ((1, float("nan")), r"time_beta\[1\] must be a finite number > 0, got nan"),
     ((1, 2, 3), r"time_beta must be a pair \(a, b\) or None, got \(1, 2, 3\)"),
     ("beta", r"time_beta must be a pair \(a, b\) or None, got 'beta' \(a str\)")],
)  # fmt: skip
def test_time_beta_out_of_range_is_refused_by_name(time_beta, message):
    with pytest.raises(ValueError, match=message):
        CotAgent("MlpPolicy", time_beta=time_beta)

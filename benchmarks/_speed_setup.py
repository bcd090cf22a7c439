"""What `speed.py`'s sections and its report share: push-T's chunk shapes on synthetic data,
the networks and agents timed, issue 12's latency targets, and the call timer."""

from __future__ import annotations

import importlib.util
import time
from typing import Any

import gymnasium as gym
import numpy as np

from agents import CotAgent, DiffusionAgent
from agents.common.base_agent import BaseAgent

HORIZON, N_OBS, N_ACT, OBS_DIM, ACT_DIM, IMAGE = 16, 2, 8, 5, 2, 96
LOWDIM_NETS = {
    "MLP": ("MlpPolicy", {}),
    "U-Net cpu": ("UnetPolicy", {"preset": "cpu"}),
    "U-Net dp": ("UnetPolicy", {"preset": "dp"}),
}
IMAGE_NET = ("CnnUnetPolicy", {"preset": "cpu", "obs_encoder_kwargs": {"crop_shape": (84, 84)}})
#: Issue 12's per-chunk targets (ms, batch 1, fast path) by (network, method, NFE).
TARGETS_MS = {
    ("MLP", "COT", 1): 1.0,
    ("MLP", "COT", 2): 1.0,
    ("U-Net cpu", "COT", 1): 3.0,
    ("U-Net cpu", "COT", 2): 5.0,
    ("U-Net dp", "COT", 2): 40.0,
}
PCA_FRAMES, PCA_LIMIT_BYTES = 25_000, 2 * 1024**3
HAVE_ORT = importlib.util.find_spec("onnxruntime") is not None
#: The thread settings the contention section compares, each with what it means.
CONTENTION_MODES = {
    "before: torch defaults": "all cores' threads for both, OpenMP's default wait policy",
    "after: library defaults": (
        "predict_threads='auto' (1 thread for this network), OMP_WAIT_POLICY=PASSIVE, learn warns"
    ),
    "after + torch.set_num_threads(1)": "what the oversubscription warning advises",
}


def lowdim_episodes(n_episodes: int, length: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Smooth random-walk episodes: states ``(length + 1, 5)``, actions ``(length, 2)``."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        actions = np.cumsum(rng.normal(0, 0.1, (length, ACT_DIM)), axis=0)
        states = np.cumsum(rng.normal(0, 0.1, (length + 1, OBS_DIM)), axis=0)
        episodes.append(
            {"observations": states.astype(np.float32), "actions": actions.astype(np.float32)}
        )
    return episodes


def image_episodes(n_episodes: int, length: int, seed: int = 0) -> list[dict[str, Any]]:
    """Episodes with a uint8 96x96 RGB camera and a 2-D agent position."""
    rng = np.random.default_rng(seed)
    episodes = lowdim_episodes(n_episodes, length, seed)
    for episode in episodes:
        pixels = rng.integers(0, 256, (length + 1, IMAGE, IMAGE, 3), dtype=np.uint8)
        episode["observations"] = {"image": pixels, "agent_pos": episode["observations"][:, :2]}
    return episodes


def chunk_spaces(images: bool) -> tuple[gym.Space, gym.spaces.Box]:
    """A chunk env's spaces: ``predict`` then maps an obs window to a whole chunk."""
    state = gym.spaces.Box(-np.inf, np.inf, (N_OBS, 2 if images else OBS_DIM), np.float32)
    obs: gym.Space = state
    if images:
        pixels = gym.spaces.Box(0, 255, (N_OBS, IMAGE, IMAGE, 3), np.uint8)
        obs = gym.spaces.Dict({"image": pixels, "agent_pos": state})
    return obs, gym.spaces.Box(-np.inf, np.inf, (HORIZON, ACT_DIM), np.float32)


def make_agent(method: str, policy: str, policy_kwargs: dict, **kwargs: Any) -> BaseAgent:
    """COT (``coupling`` in kwargs, default "cot") or DP agent of push-T's chunk shapes."""
    common = dict(
        horizon=HORIZON,
        n_obs_steps=N_OBS,
        n_action_steps=N_ACT,
        policy_kwargs=policy_kwargs,
        device="cpu",
        seed=0,
        verbose=0,
    )
    if method == "DP":
        return DiffusionAgent(policy, **common, **kwargs)
    return CotAgent(policy, **common, **kwargs)


def call_times(fn: Any, calls: int, warmup: int = 2) -> list[float]:
    """Wall seconds of ``calls`` calls of ``fn()`` after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def summary(times: list[float]) -> dict[str, float]:
    """Median and p95 of wall seconds ``times``, in milliseconds, and their count."""
    return {
        "median_ms": 1e3 * float(np.median(times)),
        "p95_ms": 1e3 * float(np.percentile(times, 95)),
        "n": len(times),
    }


def predict_latency(agent: BaseAgent, window: Any, calls: int, warmup: int = 2) -> list[float]:
    """Wall seconds of ``calls`` batch-1 ``predict`` calls on one obs window (after warm-up)."""
    chunk, _ = agent.predict(window)
    assert chunk.shape == (HORIZON, ACT_DIM)
    return call_times(lambda: agent.predict(window), calls, warmup)

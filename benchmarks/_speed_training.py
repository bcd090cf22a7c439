"""The training side of `speed.py`: training step time, COT coupling overhead, the data
pipeline's samples/s and the image PCA's time and peak memory (sections 2-5 of its docstring)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from _common import peak_rss_bytes, step_times
from _speed_setup import (
    ACT_DIM,
    HORIZON,
    IMAGE,
    IMAGE_NET,
    LOWDIM_NETS,
    N_ACT,
    N_OBS,
    make_agent,
    summary,
)

from agents.data import Demonstrations, WindowDataset
from agents.diffusion_agent import DiffusionBatchBuilder
from agents.flow.batches import FlowBatchBuilder
from agents.flow.conditions import ConditionDiscretizer
from agents.flow.coupling import make_coupling

#: The script whose ``--pca-child`` runs `pca_child` in a fresh process.
SPEED = Path(__file__).with_name("speed.py")


def training_section(
    name: str,
    policy: str,
    kwargs: dict,
    dataset: list,
    batch: int,
    warmup: int,
    measure: int,
    methods: tuple[str, ...] = ("COT", "DP"),
) -> list:
    rows = []
    for method in methods:
        agent = make_agent(method, policy, kwargs, batch_size=batch, num_workers=1)
        stats = summary(step_times(agent, dataset, warmup, measure))
        rows.append({"network": name, "method": method, "batch": batch, **stats})
        print(f"  train {name:10s} {method} batch {batch}: {stats}", flush=True)
    return rows


def coupling_overhead_section(dataset: list, rounds: int, warmup: int, measure: int) -> dict:
    """Median "cpu" U-Net step per (coupling, num_workers), runs alternating couplings."""
    policy, kwargs = LOWDIM_NETS["U-Net cpu"]
    times: dict[str, list[float]] = {}
    for _ in range(rounds):
        for workers in (1, 0):
            for coupling in ("independent", "cot"):
                agent = make_agent(
                    "COT", policy, kwargs, coupling=coupling, batch_size=256, num_workers=workers
                )
                key = f"{coupling}, num_workers={workers}"
                times.setdefault(key, []).extend(step_times(agent, dataset, warmup, measure))
    out = {key: summary(t) for key, t in times.items()}
    for key, stats in out.items():
        print(f"  coupling {key}: {stats}", flush=True)
    return out


def data_section(dataset: list, images: list, builds: int) -> list:
    """Samples/s of the batch builders, in the calling process."""
    demos = Demonstrations.from_dataset(dataset)
    windows = WindowDataset(demos, HORIZON, N_OBS, N_ACT)
    conditions = ConditionDiscretizer(64).fit_predict(windows.lowdim_condition_features())
    image_windows = WindowDataset(Demonstrations.from_dataset(images), HORIZON, N_OBS, N_ACT)
    builders = {
        "FlowBatchBuilder, cot coupling (batch 256)": (
            FlowBatchBuilder(windows, make_coupling("cot"), conditions, 256),
            256,
        ),
        "FlowBatchBuilder, independent (batch 256)": (
            FlowBatchBuilder(windows, make_coupling("independent"), None, 256),
            256,
        ),
        "DiffusionBatchBuilder (batch 256)": (DiffusionBatchBuilder(windows, 100, 256), 256),
        "FlowBatchBuilder, images 96x96, independent (batch 64)": (
            FlowBatchBuilder(image_windows, make_coupling("independent"), None, 64),
            64,
        ),
    }
    rows = []
    for name, (build, batch) in builders.items():
        build(np.random.default_rng(0))
        start = time.perf_counter()
        for b in range(builds):
            build(np.random.default_rng([1, b]))
        seconds = (time.perf_counter() - start) / builds
        rows.append({"builder": name, "batch_ms": 1e3 * seconds, "samples_per_s": batch / seconds})
        print(f"  data {name}: {rows[-1]}", flush=True)
    return rows


def pca_child(n_frames: int) -> None:
    """Encode ``n_frames`` synthetic 96x96x3 frames as `CotAgent` does; print JSON stats.

    ``CotAgent.condition_features``: fit the image PCA on a frame subsample, then encode every
    frame in blocks, as the first `learn` on an image dataset does (before K-means).
    """
    rng = np.random.default_rng(0)
    images = np.empty((n_frames, IMAGE, IMAGE, 3), np.uint8)
    for lo in range(0, n_frames, 1000):  # filled in blocks: no full-size int64 temporary
        images[lo : lo + 1000] = rng.integers(0, 256, images[lo : lo + 1000].shape, np.uint8)
    length = 100
    demos = Demonstrations(  # built directly: from_dataset would concatenate a second copy
        observations={"image": images},
        actions=rng.normal(size=(n_frames, ACT_DIM)).astype(np.float32),
        episode_ends=np.arange(length, n_frames + 1, length),
    )
    windows = WindowDataset(demos, HORIZON, N_OBS, N_ACT)
    agent = make_agent("COT", *IMAGE_NET, pca_components=50)
    rss_before = peak_rss_bytes()
    tracemalloc.start()
    start = time.perf_counter()
    features = agent.condition_features(windows)
    total = time.perf_counter() - start
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    stats = {
        "frames": n_frames,
        "dataset_bytes": images.nbytes,
        "fit_frames": min(n_frames, agent.image_pca.max_fit_frames),
        "components": agent.image_pca.n_components,
        "feature_dim": features.shape[1],
        "fit_s": agent.image_pca.fit_seconds,
        "fit_and_encode_s": total,
        "rss_before_fit_bytes": rss_before,
        "peak_rss_bytes": peak_rss_bytes(),
        "traced_peak_bytes": traced_peak,
    }
    print(json.dumps(stats))


def pca_section(n_frames: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, str(SPEED), "--pca-child", str(n_frames)],
        check=True,
        capture_output=True,
        text=True,
        env=env,
    )
    stats = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"  pca: {stats}", flush=True)
    return stats

"""push-T from pixels on a CPU budget: step time, learning curves and COT's image conditions.

The image twin of ``benchmarks/pusht_recipe.py``: the same runs, evaluation (50 held-out
seeds, mean max coverage and success) and resumable checkpoints, on the
``pixels_agent_pos`` observations (a 96x96 frame and the agent position) with the CPU image
recipe of `cot_gym.tasks.PUSHT_PIXEL_CPU_RECIPE` (small convolutional backbone, "small"
U-Net, batch 64). Subcommands:

- ``profile``: a training step of each candidate backbone on one thread (CPU and wall ms,
  median), and the chosen one's step split into batch, forward, backward and optimiser.
- ``speedups``: the recipe's training step against crop-by-gather, channels-last,
  unfused-AdamW, ``torch.compile`` and bf16 variants, A/B in one process (alternating
  rounds, medians).
- ``run``: ``pusht_recipe.py run`` with this recipe's defaults (any of its options may be
  given, e.g. ``--method cfm``, ``--resume``, ``--stop-at``); runs go to ``runs/pusht_pixels``.
- ``conditions``: the image PCA and K-means conditions on the demos, with the memory and
  time they take, and how much each coupling, and each of COT's levers (batches drawn
  cluster by cluster, K, gamma), shortens the (noise, chunk) pairs.
- ``straightness``: ``pusht_recipe.py straightness`` on these runs: each flow's Euler NFE 1
  (and midpoint NFE 2) chunk against the dopri5 chunk of the same noise, held-out windows.
- ``report``: ``docs/results/pusht_pixels.md`` (+ ``.json``, ``.png``) from what exists.

``benchmarks/run_pusht_pixels.sh`` chains COT, CFM and Diffusion Policy, resuming each.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pusht_recipe
import torch
from _common import describe_machine, repo_relative, write_atomic
from _pair_costs import mean_pair_cost, record_cluster_rows, record_crossing_pairs
from stable_baselines3.common.callbacks import BaseCallback

from agents.config import CotConfig
from cot_gym.tasks import PUSHT_PIXEL_CPU_RECIPE

RUNS = Path("runs/pusht_pixels")
RESULTS = Path("docs/results")
OBS = "pixels_agent_pos"
#: Backbones the profile compares (``obs_encoder_kwargs`` of ``CnnUnetPolicy``); the first
#: is the recipe's (`SmallConvNet`'s defaults).
CANDIDATES: dict[str, dict[str, Any]] = {
    "small-cnn 32/64/128, 84 crop": {"backbone": "small-cnn"},
    "small-cnn 16/32/64, 84 crop": {"backbone": "small-cnn",
                                    "backbone_kwargs": {"widths": (16, 32, 64)}},
    "small-cnn 32/64/128/128, 84 crop": {"backbone": "small-cnn",
                                         "backbone_kwargs": {"widths": (32, 64, 128, 128)}},
    "small-cnn 32/64/128, 96 (no crop)": {"backbone": "small-cnn", "crop_shape": None},
    "small-cnn 32/64/128, patch 2": {"backbone": "small-cnn",
                                     "backbone_kwargs": {"patch": 2}},
    "resnet18, 84 crop": {"backbone": "resnet18"},
}  # fmt: skip
#: Steps the profile times per candidate after its warm-up (fewer for the ResNet-18).
PROFILE_STEPS, PROFILE_WARMUP = 30, 5


def recipe_policy_kwargs(obs_encoder_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """The recipe's ``policy_kwargs``, its encoder settings replaced if given."""
    kwargs = json.loads(json.dumps(PUSHT_PIXEL_CPU_RECIPE["policy_kwargs"]))
    if obs_encoder_kwargs is not None:
        kwargs["obs_encoder_kwargs"] = obs_encoder_kwargs
    return kwargs


def synthetic_demos(episodes: int, steps: int, seed: int = 0) -> list[dict[str, Any]]:
    """push-T-shaped demos (96x96 uint8 frames, agent position, 2-D actions) of noise: a
    step's cost does not depend on what the pixels show."""
    rng = np.random.default_rng(seed)
    return [
        {
            "observations": {
                "pixels": rng.integers(0, 256, (steps + 1, 96, 96, 3), dtype=np.uint8),
                "agent_pos": rng.uniform(0, 512, (steps + 1, 2)),
            },
            "actions": rng.uniform(0, 512, (steps, 2)),
        }
        for _ in range(episodes)
    ]


class StepClock(BaseCallback):
    """CPU (this process) and wall time at the end of every training step."""

    def __init__(self) -> None:
        super().__init__()
        self.cpu: list[float] = []
        self.wall: list[float] = []

    def _on_step(self) -> bool:
        self.cpu.append(time.process_time())
        self.wall.append(time.perf_counter())
        return True


def make_agent(obs_encoder_kwargs: dict[str, Any] | None, method: str = "cot", **extra: Any):
    """A fresh agent of the recipe (batch, learning rate, chunk layout of push-T)."""
    from agents import CotAgent, DiffusionAgent

    common = dict(
        horizon=16, n_obs_steps=2, n_action_steps=2,
        batch_size=PUSHT_PIXEL_CPU_RECIPE["batch_size"],
        learning_rate=PUSHT_PIXEL_CPU_RECIPE["learning_rate"],
        policy_kwargs=recipe_policy_kwargs(obs_encoder_kwargs), device="cpu", seed=0,
        verbose=0,
    )  # fmt: skip
    common.update(extra)
    if method == "dp":
        return DiffusionAgent("CnnUnetPolicy", nfe=20, **common)
    return CotAgent("CnnUnetPolicy", coupling=pusht_recipe.METHODS[method], **common)


#: The run method (`pusht_recipe.METHODS`) of each coupling.
METHOD_OF_COUPLING = {coupling: method for method, coupling in pusht_recipe.METHODS.items()}


def phase_times(agent, demos, repeats: int) -> dict[str, float]:
    """Median CPU ms of each part of a training step of ``agent`` (trained one step, so
    built): building the batch (gather, normalise, couple), forward (loss), backward,
    optimiser + EMA."""
    from torch.utils.data import default_convert

    from agents.data import Demonstrations

    windows = agent._setup(Demonstrations.from_dataset(demos))
    builder = agent._batch_builder(windows, agent._prepare_training(windows))
    trainer = agent._trainer(1)
    parts: dict[str, list[float]] = {"batch": [], "forward": [], "backward": [], "optimiser": []}
    for r in range(repeats):
        t0 = time.process_time()
        # As the training loader hands it over: numpy arrays become tensors.
        batch = agent._to_device(default_convert(builder(np.random.default_rng(r))))
        t1 = time.process_time()
        loss = trainer(batch)
        t2 = time.process_time()
        agent.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t3 = time.process_time()
        agent.optimizer.step()
        agent.ema.update(agent.policy)
        t4 = time.process_time()
        for key, (a, b) in zip(parts, [(t0, t1), (t1, t2), (t2, t3), (t3, t4)], strict=True):
            parts[key].append(1000 * (b - a))
    return {k: float(np.median(v)) for k, v in parts.items()}


def profile(args: argparse.Namespace) -> None:
    """Time a training step of each candidate on one thread; write the profile JSON."""
    torch.set_num_threads(1)
    demos = synthetic_demos(args.episodes, args.episode_length)
    # Other jobs on the machine slow even a one-thread step's CPU time (shared caches, SMT).
    load_before = os.getloadavg()[0]
    rows = []
    for name, encoder in CANDIDATES.items():
        if args.only and name not in args.only:
            continue
        agent = make_agent(encoder)
        steps = PROFILE_STEPS if encoder["backbone"] != "resnet18" else 6
        clock = StepClock()
        agent.learn(demos, PROFILE_WARMUP + steps + 1, callback=clock, progress_bar=False)
        cpu = np.diff(clock.cpu[PROFILE_WARMUP:]) * 1000
        wall = np.diff(clock.wall[PROFILE_WARMUP:]) * 1000
        encoder_params = sum(p.numel() for p in agent.policy.obs_encoder.parameters())
        row = {
            "candidate": name, "obs_encoder_kwargs": encoder, "steps_timed": steps,
            "cpu_ms_median": float(np.median(cpu)), "wall_ms_median": float(np.median(wall)),
            "cpu_ms_min": float(cpu.min()),
            "encoder_parameters": encoder_params,
            "parameters": sum(p.numel() for p in agent.policy.parameters()),
        }  # fmt: skip
        if name == next(iter(CANDIDATES)):
            row["phases_cpu_ms"] = phase_times(agent, demos, args.phase_repeats)
        rows.append(row)
        print(json.dumps(row), flush=True)
    record = {
        "machine": describe_machine(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_average": [load_before, os.getloadavg()[0]],
        "batch_size": PUSHT_PIXEL_CPU_RECIPE["batch_size"],
        "n_obs_steps": 2,
        "method": "cot",
        "rows": rows,
    }
    path = Path(args.out) / "profile.json"
    write_atomic(path, json.dumps(record, indent=2) + "\n")
    print(f"wrote {path}")


#: Training-step variants ``speedups`` times against the recipe's own step.
STEP_VARIANTS = (
    "recipe", "crop by gather", "channels-last encoder", "unfused AdamW", "torch.compile",
    "bf16 autocast", "bf16 autocast, channels-last",
)  # fmt: skip


class StepVariants:
    """Switches one agent's training step between `STEP_VARIANTS` in place: the random crop
    by one gather (`agents.nets.vision.ImageCrop` before it sliced per image on the CPU), the
    convolutional backbone in channels-last memory format (weights and input), AdamW
    without its fused kernel (the recipe's is fused), the encoder and U-Net compiled by
    ``torch.compile`` (compiled on first use; `compile_s` is that first step's wall time),
    or the forward pass and loss under CPU autocast to bfloat16 (`autocast`; weights,
    gradients and AdamW stay float32), alone or with the channels-last backbone."""

    def __init__(self, agent) -> None:
        from agents.nets.conv import SmallConvNet

        self.agent = agent
        self.backbone = next(m for m in agent.policy.modules() if isinstance(m, SmallConvNet))
        self.crop = agent.policy.obs_encoder.crop
        self.eager = (agent.policy.obs_encoder, agent.policy.net)
        self.fused = agent.optimizer
        settings = {k: self.fused.defaults[k] for k in ("lr", "betas", "eps", "weight_decay")}
        self.unfused = torch.optim.AdamW(agent.policy.parameters(), **settings, fused=False)
        self.compiled: tuple[Any, Any] | None = None
        self.compile_s: float | None = None
        self.bf16 = False
        self._hook = None

    def autocast(self) -> torch.autocast:
        """The context the variant's forward pass and loss run in."""
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16)

    def set(self, variant: str) -> None:
        policy = self.agent.policy
        channels_last = variant in ("channels-last encoder", "bf16 autocast, channels-last")
        self.backbone.to(memory_format=torch.channels_last if channels_last else
                         torch.contiguous_format)  # fmt: skip
        if self._hook is not None:
            self._hook.remove()
            self._hook = None
        if channels_last:
            self._hook = self.backbone.register_forward_pre_hook(
                lambda _, inputs: (inputs[0].contiguous(memory_format=torch.channels_last),)
            )
        self.crop.cpu_slices = variant != "crop by gather"
        self.agent.optimizer = self.unfused if variant == "unfused AdamW" else self.fused
        self.bf16 = variant.startswith("bf16 autocast")
        if variant == "torch.compile" and self.compiled is None:
            self.compiled = (torch.compile(self.eager[0]), torch.compile(self.eager[1]))
        policy.obs_encoder, policy.net = (
            self.compiled if variant == "torch.compile" else self.eager
        )  # fmt: skip


def speedups(args: argparse.Namespace) -> None:
    """A/B of `STEP_VARIANTS` in one process on one thread: rounds of ``--steps`` timed
    training steps per variant, the variants alternating within each round; medians."""
    from torch.utils.data import default_convert

    from agents.data import Demonstrations

    torch.set_num_threads(1)
    demos = synthetic_demos(args.episodes, args.episode_length)
    agent = make_agent(None)
    agent.learn(demos, 2, progress_bar=False)
    windows = agent._setup(Demonstrations.from_dataset(demos))
    builder = agent._batch_builder(windows, agent._prepare_training(windows))
    trainer = agent._trainer(1)
    switch = StepVariants(agent)
    variants = [v for v in STEP_VARIANTS if not args.only or v in args.only]
    load_before = os.getloadavg()[0]
    # The same loss from the same weights and batch: the variants compute the same step.
    probe = agent._to_device(default_convert(builder(np.random.default_rng(0))))
    losses = {}
    for variant in variants:
        switch.set(variant)
        begin = time.perf_counter()
        torch.manual_seed(0)  # the same random crop for every variant
        with switch.autocast():
            losses[variant] = trainer(probe).item()
        if variant == "torch.compile":
            trainer(probe).backward()  # compiles the backward graph too
            agent.optimizer.zero_grad(set_to_none=True)
            switch.compile_s = time.perf_counter() - begin
    times: dict[str, list[float]] = {v: [] for v in variants}
    for r in range(args.rounds):
        for variant in variants:
            switch.set(variant)
            for s in range(args.steps):
                begin = time.process_time()
                batch = agent._to_device(default_convert(builder(np.random.default_rng([r, s]))))
                with switch.autocast():
                    loss = trainer(batch)
                agent.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                agent.optimizer.step()
                agent.ema.update(agent.policy)
                times[variant].append(1000 * (time.process_time() - begin))
    recipe_ms = float(np.median(times["recipe"])) if "recipe" in times else None
    rows = []
    for variant in variants:
        median = float(np.median(times[variant]))
        rows.append({
            "variant": variant, "cpu_ms_median": median, "cpu_ms_min": float(min(times[variant])),
            "steps_timed": len(times[variant]),
            "speedup": None if recipe_ms is None else recipe_ms / median,
            "probe_loss": losses[variant],
        })  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    flags = [f"--rounds {args.rounds}", f"--steps {args.steps}"]
    if args.only:
        flags.append("--only " + " ".join(shlex.quote(v) for v in args.only))
    record = {
        "command": " ".join(["python benchmarks/pusht_pixels.py speedups", *flags]),
        "machine": describe_machine(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_average": [load_before, os.getloadavg()[0]],
        "rounds": args.rounds, "steps_per_round": args.steps, "compile_s": switch.compile_s,
        "rows": rows,
    }  # fmt: skip
    path = Path(args.out) / "speedups.json"
    write_atomic(path, json.dumps(record, indent=2) + "\n")
    print(f"wrote {path}")


def speedup_lines(record: dict[str, Any]) -> list[str]:
    """The ``speedups`` A/B table."""
    lines = [
        "### Step variants, A/B",
        "",
        f"`{record.get('command', 'python benchmarks/pusht_pixels.py speedups')}`, "
        f"{record['machine']}, {record['date']}"
        f"{_load(record)}: one agent, one process, one thread; {record['rounds']} rounds of "
        f"{record['steps_per_round']} timed steps per variant, the variants alternating within "
        "each round (so a change in the machine's load reaches all of them); a step is a whole "
        "training step (batch, coupling, forward, backward, AdamW, EMA), CPU ms. *probe loss*: "
        "the loss of one fixed batch from the same weights and crop, per variant (the same "
        "computation; bf16 rounds its matmuls and convolutions)."
        + ("" if record["compile_s"] is None else
           f" `torch.compile`'s first step (compiling forward and backward) took "
           f"{record['compile_s']:.0f} s."),
        "",
        "| variant | CPU ms / step, median | fastest | steps timed | speedup vs recipe "
        "| probe loss |",
        "|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in record["rows"]:
        speedup = "" if r["speedup"] is None else f"{r['speedup']:.2f}x"
        lines.append(
            f"| {r['variant']} | {r['cpu_ms_median']:.1f} | {r['cpu_ms_min']:.1f} "
            f"| {r['steps_timed']} | {speedup} | {r['probe_loss']:.6f} |"
        )
    return [*lines, ""]


#: (coupling, K) rows of the conditions diagnostic, at the recipe's batch and 4x it.
CONDITION_GRID = [("independent", None), ("ot", None), ("cot", 16), ("cot", 64), ("cot", 256)]
#: (K, rows per cluster, gamma) of COT's levers on images, at the recipe's batch: batches
#: drawn cluster by cluster (`agents.flow.cluster_draw`), K, and the hard gamma limit.
LEVER_GRID = [
    (64, None, "adaptive"), (64, 4, "adaptive"), (64, 8, "adaptive"), (64, 16, "adaptive"),
    (64, 32, "adaptive"), (64, 64, "adaptive"), (16, 8, "adaptive"), (16, 16, "adaptive"),
    (256, 8, "adaptive"), (256, 16, "adaptive"), (256, 32, "adaptive"), (64, None, float("inf")),
    (64, 16, float("inf")),
]  # fmt: skip
#: PCA components per frame whose kept variance the diagnostic reports (the agent's: 50).
PCA_PREFIXES = (8, 16, 32, 50)


def variance_kept(pca, frames: np.ndarray) -> dict[str, float]:
    """Share of ``frames``' variance (about the fitted mean) the first ``k`` components keep,
    for each ``k`` of :data:`PCA_PREFIXES` up to the fitted number."""
    centred = frames - pca.mean_
    total = float((centred**2).sum())
    kept = {}
    for k in (k for k in PCA_PREFIXES if k <= len(pca.components_)):
        scores = centred @ pca.components_[:k].T
        kept[str(k)] = float((scores**2).sum() / total)  # orthonormal rows: ||proj||^2
    return kept


def conditions(args: argparse.Namespace) -> None:
    """COT's image conditions on the demos: memory, PCA, clusters, pair lengths."""
    import tracemalloc

    from agents.cot_agent import _image_frames
    from agents.data import Demonstrations

    torch.set_num_threads(1)
    rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # noqa: E731  GiB
    start = time.perf_counter()
    rss_before = rss()
    dataset = pusht_recipe.demo_dataset(OBS, args.episodes, args.pool, Path(args.out) / "datasets")
    demos = Demonstrations.from_dataset(dataset)
    memory = {
        "demos": args.episodes,
        "frames": len(demos.actions),
        "pixels_gib": demos.observations["pixels"].nbytes / 2**30,
        "load_s": time.perf_counter() - start,
        "peak_rss_gib_before": rss_before,
        "peak_rss_gib_after_load": rss(),
    }
    print(json.dumps(memory), flush=True)
    first = make_agent(None, "cot")
    windows = first._setup(demos)
    tracemalloc.start()
    begin = time.perf_counter()
    features = first.condition_features(windows)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    pca = first.image_pca
    held_out = np.random.default_rng(1).choice(len(demos.actions), args.held_out, replace=False)
    record: dict[str, Any] = {
        "machine": describe_machine(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "memory": memory,
        "pca": {
            "components_per_frame": len(pca.components_),
            "fit_frames": int(min(pca.max_fit_frames, len(demos.actions))),
            "fit_s": pca.fit_seconds,
            "fit_and_transform_s": time.perf_counter() - begin,
            "peak_traced_gib": peak / 2**30,
            "feature_dim": int(features.shape[1]),
            "variance_kept_held_out": variance_kept(pca, _image_frames(windows, np.sort(held_out))),
        },
    }
    print(json.dumps(record["pca"]), flush=True)
    spread = float(((features - features.mean(0)) ** 2).sum())
    fits: dict[int, tuple[np.ndarray, float]] = {}  # K -> (conditions, K-means s), fitted once

    def fitted_conditions(agent) -> tuple[np.ndarray, float]:
        k = agent.config.n_clusters
        if k not in fits:
            fits[k] = agent.discretizer.fit_predict(features), agent.discretizer.fit_seconds
        return fits[k]

    rows = []
    recipe_batch = PUSHT_PIXEL_CPU_RECIPE["batch_size"]
    for batch_size in (recipe_batch, 4 * recipe_batch):
        for coupling, k in CONDITION_GRID:
            extra = {"n_clusters": k} if k is not None else {}
            agent = make_agent(None, METHOD_OF_COUPLING[coupling], batch_size=batch_size, **extra)
            agent.image_pca = pca  # fitted once: the same features for every row
            agent_windows = agent._setup(demos)
            fitted, row = None, {"coupling": coupling, "n_clusters": k, "batch_size": batch_size}
            if coupling == "cot":
                fitted, kmeans_s = fitted_conditions(agent)
                _, counts = np.unique(fitted, axis=0, return_counts=True)
                p = counts / counts.sum()
                row.update(
                    kmeans_s=kmeans_s,
                    within_cluster_variance=float(((features - fitted) ** 2).sum() / spread),
                    batch_rows_per_cluster=float(1 + (batch_size - 1) * np.sum(p**2)),
                )
            builder = agent._batch_builder(agent_windows, fitted)
            crossing = record_crossing_pairs(builder.coupling)
            row["pair_cost"] = mean_pair_cost(builder, args.batches, args.seed)
            row["cross_cluster_pairs"] = float(np.mean(crossing)) if crossing else None
            rows.append(row)
            print(json.dumps(row), flush=True)
    record["couplings"] = rows
    independent = next(r["pair_cost"] for r in rows if r["coupling"] == "independent")
    levers = []
    for k, m, gamma in LEVER_GRID:
        agent = make_agent(None, "cot", n_clusters=k, rows_per_cluster=m, gamma=gamma)
        agent.image_pca = pca
        fitted, _ = fitted_conditions(agent)
        builder = agent._batch_builder(agent._setup(demos), fitted)
        crossing = record_crossing_pairs(builder.coupling)
        sharing = record_cluster_rows(builder.coupling)
        cost = mean_pair_cost(builder, args.batches, args.seed)
        row = {
            "n_clusters": k, "rows_per_cluster": m, "gamma": _gamma(gamma), "pair_cost": cost,
            "vs_independent": cost / independent, "batch_rows_per_cluster": float(np.mean(sharing)),
            "cross_cluster_pairs": float(np.mean(crossing)),
        }  # fmt: skip
        levers.append(row)
        print(json.dumps(row), flush=True)
    record["levers"] = levers
    if args.encoder_from:
        record["encoder_levers"] = encoder_levers(Path(args.encoder_from), demos, independent, args)
    path = Path(args.out) / "conditions.json"
    write_atomic(path, json.dumps(record, indent=2) + "\n")
    print(f"wrote {path}")


#: (K, rows per cluster) of COT's levers on the conditions of a trained policy's encoder.
ENCODER_LEVER_GRID = [(64, None), (64, 8), (64, 16), (16, 16)]


def encoder_features(agent, windows, batch: int = 256) -> np.ndarray:
    """``(N, G)``: ``agent``'s EMA observation encoder on every window (in eval mode, so
    images centre-cropped): the features its network is conditioned on."""
    model = agent.inference_model
    parts = []
    with torch.no_grad():
        for lo in range(0, len(windows), batch):
            obs = windows.batch(np.arange(lo, min(lo + batch, len(windows))))["obs"]
            parts.append(model.encode({k: torch.as_tensor(v) for k, v in obs.items()}).numpy())
    return np.concatenate(parts)


def encoder_levers(
    model_path: Path, demos, independent: float, args: argparse.Namespace
) -> dict[str, Any]:
    """The levers' pair lengths with COT's conditions clustered from a trained policy's own
    encoder features (`encoder_features`) instead of the image PCA."""
    import agents
    from agents.flow.conditions import ConditionDiscretizer

    trained = agents.load(model_path, device="cpu")
    begin = time.process_time()
    features = encoder_features(trained, trained._setup(demos))
    record: dict[str, Any] = {
        "model": repo_relative(model_path), "step": trained.num_timesteps,
        "feature_dim": int(features.shape[1]), "encode_cpu_s": time.process_time() - begin,
        "rows": [],
    }  # fmt: skip
    spread = float(((features - features.mean(0)) ** 2).sum())
    fits: dict[int, np.ndarray] = {}
    for k, m in ENCODER_LEVER_GRID:
        if k not in fits:
            fits[k] = ConditionDiscretizer(k, seed=0).fit_predict(features)
        agent = make_agent(None, "cot", n_clusters=k, rows_per_cluster=m)
        builder = agent._batch_builder(agent._setup(demos), fits[k])
        crossing = record_crossing_pairs(builder.coupling)
        sharing = record_cluster_rows(builder.coupling)
        cost = mean_pair_cost(builder, args.batches, args.seed)
        row = {
            "n_clusters": k, "rows_per_cluster": m, "gamma": "adaptive", "pair_cost": cost,
            "vs_independent": cost / independent, "batch_rows_per_cluster": float(np.mean(sharing)),
            "cross_cluster_pairs": float(np.mean(crossing)),
            "within_cluster_variance": float(((features - fits[k]) ** 2).sum() / spread),
        }  # fmt: skip
        record["rows"].append(row)
        print(json.dumps(row), flush=True)
    return record


#: The issue's targets: COT within 120 minutes of one core (training CPU time).
TARGET_CPU_MIN = 120
TARGETS = [("midpoint-2", "coverage", 0.80), ("midpoint-2", "success", 0.40),
           ("euler-1", "coverage", 0.70)]  # fmt: skip
#: Columns of the final table: the flows' and Diffusion Policy's samplers.
FINAL_FLOW = ["euler-1", "midpoint-2", "midpoint-4"]
FINAL_DP = ["ddim-10", "ddim-20", "ddim-100"]


#: Runs whose name starts so are the levers' short runs (`lever_run_lines`).
LEVER_PREFIX = "lever-"


def _gamma(value: Any) -> str:
    return "adaptive" if value in (None, "adaptive") else f"{float(value):g}"


def lever_pair_lines(
    levers: list[dict[str, Any]], encoder: dict[str, Any] | None = None
) -> list[str]:
    """The pair-length diagnostic of COT's levers (``conditions``' ``LEVER_GRID``, and
    ``ENCODER_LEVER_GRID`` on a trained encoder's features where measured)."""
    lines = [
        "### COT's levers: pair lengths",
        "",
        "The same demos, image PCA conditions and seeded batches as the table above, COT at "
        f"batch {PUSHT_PIXEL_CPU_RECIPE['batch_size']}: *rows per cluster* m draws each batch "
        "as B / m groups of m rows of one cluster (`CotConfig.rows_per_cluster`, "
        "`agents/flow/cluster_draw.py`; every row is still each sample with probability 1 / N), "
        "*gamma* inf pairs within clusters only. *batch rows sharing a row's cluster* is "
        "measured on the batches the coupling saw (the row itself included).",
    ]
    rows = [("image PCA", r) for r in levers]
    if encoder:
        lines += [
            "",
            f"*EMA encoder*: the conditions clustered (K-means, K as given) from the "
            f"{encoder['feature_dim']}-D output of the observation encoder of "
            f"`{encoder['model']}` at step {encoder['step']} (`python benchmarks/pusht_pixels.py "
            f"conditions --encoder-from {encoder['model']}`; encoding every window took "
            f"{encoder['encode_cpu_s']:.0f} CPU s) instead of the image PCA.",
        ]
        rows += [("EMA encoder", r) for r in encoder["rows"]]
    lines += [
        "",
        "| features | K | rows per cluster | gamma | batch rows sharing a row's cluster "
        "| mean squared pair distance | vs independent | pairs across clusters |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for features, r in rows:
        lines.append(
            f"| {features} | {r['n_clusters']} | {r['rows_per_cluster'] or 'uniform'} "
            f"| {_gamma(r['gamma'])} "
            f"| {r['batch_rows_per_cluster']:.1f} | {r['pair_cost']:.2f} "
            f"| {r['vs_independent']:.3f} | {100 * r['cross_cluster_pairs']:.1f} % |"
        )
    return [*lines, ""]


def _lever_key(config: dict[str, Any]) -> tuple[Any, ...]:
    return (clusters(config), config.get("rows_per_cluster"), _gamma(config.get("gamma")))


def lever_run_lines(runs: list[dict[str, Any]], levers: list[dict[str, Any]]) -> list[str]:
    """Short training runs of the levers: the last curve point of each, with its pairs'
    length from the diagnostic and its straightness where measured."""
    ratio = {
        (r["n_clusters"], r["rows_per_cluster"], _gamma(r["gamma"])): r["vs_independent"]
        for r in levers
    }
    lines = [
        "### COT's levers: short training runs",
        "",
        "Each: `python benchmarks/pusht_pixels.py run --name NAME --method METHOD --seed SEED "
        "--episodes DEMOS --steps STEPS --eval-every STEPS` with the lever's options "
        "(`--rows-per-cluster`, `--n-clusters`, `--gamma`), the recipe otherwise (batch, "
        "learning rate; warm-up and cosine decay over the run's own steps), on the first DEMOS "
        "of the 1000 collected demos; the final EMA model on the 50 held-out seeds, coverage "
        "/ success. *pairs vs independent*: the lever's row of the pair table above; "
        "*straightness*: the Euler NFE 1 chunk's distance from the dopri5 chunk (below).",
        "",
        "| run | method | seed | demos | K | rows per cluster | gamma | pairs vs independent "
        "| steps | train CPU min | euler-1 | midpoint-2 | straightness, euler-1 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        c, last = r["config"], r["points"][-1]
        cot = c["method"] == "cot"
        # Independent pairing is the reference length itself.
        pairs = ratio.get(_lever_key(c)) if cot else 1.0 if c["method"] == "cfm" else None
        straight = r.get("straightness", {}).get("euler-1", {}).get("distance")
        lines.append(
            f"| {c['name']} | {c['method']} | {c['seed']} | {c['episodes']} "
            f"| {clusters(c) or ''} | {(c.get('rows_per_cluster') or 'uniform') if cot else ''} "
            f"| {_gamma(c.get('gamma')) if cot else ''} "
            f"| {'' if pairs is None else f'{pairs:.3f}'} | {last['step']} "
            f"| {last['train_cpu_s'] / 60:.1f} | {pusht_recipe._cell(last, 'euler-1')} "
            f"| {pusht_recipe._cell(last, 'midpoint-2')} "
            f"| {'' if straight is None else f'{straight:.3f}'} |"
        )
    machines = sorted({r["config"]["machine"] for r in runs})
    dates = sorted(r["config"]["date"] for r in runs)
    lines += ["", f"Machine: {'; '.join(machines)}; trained {dates[0]} to {dates[-1]}."]
    return [*lines, ""]


def straightness_lines(runs: list[dict[str, Any]]) -> list[str]:
    """Each measured run's few-step chunks against dopri5 (``straightness``)."""
    first = runs[0]["straightness"]
    lines = [
        "## Straightness",
        "",
        f"`python benchmarks/pusht_pixels.py straightness`: on {first['windows']} observation "
        f"windows drawn from expert demos on the first {first['episodes']} held-out seeds "
        f"({pusht_recipe.EVAL_SEED} on; no run trains on them), each run's latest EMA model "
        "integrates one noise draw per window with Euler NFE 1 (midpoint NFE 2) and with "
        "dopri5 (rtol = atol = 1e-5); *distance* is the mean over windows of the "
        "root-mean-square difference per chunk entry, in "
        f"{first['units']}; per dimension (x, y) the same over the chunk rows. 0 is a "
        "straight flow, where one Euler step is exact.",
        "",
        "| run | method | seed | K | step | euler-1 distance | euler-1 per dimension (x, y) "
        "| midpoint-2 distance | dopri5 NFE per batch of 64 | euler-1 coverage at that step |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        c, m = r["config"], r["straightness"]
        euler, mid = m["euler-1"], m["midpoint-2"]
        point = next((p for p in r["points"] if p["step"] == m["step"]), None)
        coverage = point["euler-1"]["coverage"] if point and "euler-1" in point else None
        lines.append(
            f"| {c['name']} | {c['method']} | {c['seed']} | {clusters(c) or ''} | {m['step']} "
            f"| {euler['distance']:.3f} "
            f"| {', '.join(f'{v:.3f}' for v in euler['per_dimension'])} "
            f"| {mid['distance']:.3f} | {euler['reference_nfe']:.0f} "
            f"| {'' if coverage is None else f'{coverage:.3f}'} |"
        )
    return [*lines, ""]


def _cells(scores: dict[str, Any], labels: list[str]) -> list[str]:
    return [
        f"{scores[k]['coverage']:.3f} / {scores[k]['success']:.2f}" if k in scores else "—"
        for k in labels
    ]


def target_lines(runs: list[dict[str, Any]]) -> list[str]:
    """Per COT run of the main recipe (the default K): each target met (first checkpoint within
    the budget that meets it) or the best reached within the budget."""
    lines = []
    for r in runs:
        c = r["config"]
        if c["method"] != "cot" or clusters(c) != CotConfig.n_clusters:
            continue
        within = [p for p in r["points"] if p["train_cpu_s"] <= 60 * TARGET_CPU_MIN]
        for label, metric, goal in TARGETS:
            scored = [p for p in within if label in p]
            if not scored:
                lines.append(f"- {c['name']} s{c['seed']}: no checkpoint yet for {label}")
                continue
            met = [p for p in scored if p[label][metric] >= goal]
            if met:
                p = met[0]
                verdict = (f"**met** at step {p['step']} ({p['train_cpu_s'] / 60:.0f} CPU min): "
                           f"{p[label][metric]:.3f}")  # fmt: skip
            else:
                p = max(scored, key=lambda q: q[label][metric])
                verdict = (f"**not met** ({scored[-1]['train_cpu_s'] / 60:.0f} of "
                           f"{TARGET_CPU_MIN} CPU min trained so far); best "
                           f"{p[label][metric]:.3f} at step {p['step']}")  # fmt: skip
            lines.append(f"- {c['name']} s{c['seed']}, {label} {metric} >= {goal:g}: {verdict}")
    return lines


def clusters(config: dict[str, Any]) -> int | None:
    """K of a COT run (the agent's default where the run did not set it); None otherwise."""
    if config["method"] != "cot":
        return None
    return config.get("n_clusters") or CotConfig.n_clusters


def _load(record: dict[str, Any]) -> str:
    """The machine's 1-minute load average before / after a measurement, if recorded."""
    if "load_average" not in record:
        return ""
    before, after = record["load_average"]
    return f" (1-minute load average {before:.1f} before, {after:.1f} after)"


def graded_in_success_vs_nfe(results: Path) -> dict[str, dict[str, Any]]:
    """The sampler grids `success_vs_nfe.py` graded these runs' models on, by run folder
    (``imported_from``): its push-T pixel row takes them over (``import-recipe``), so the
    grid is evaluated once and both tables show the same numbers. Scores are coverage."""
    record = _committed(results / "success_vs_nfe.json", "runs") or {}
    graded = {}
    for runs in record.get("pusht-pixels", {}).values():
        for run in runs:
            if run.get("imported_from"):
                scores = {label: {"coverage": e["score"], "success": e["success"]}
                          for label, e in run["evals"].items()}  # fmt: skip
                graded[run["imported_from"]] = {"step": run["steps"], "scores": scores}
    return graded


def _committed(path: Path, key: str) -> Any:
    return json.loads(path.read_text()).get(key) if path.exists() else None


def report(args: argparse.Namespace) -> None:
    """Write ``docs/results/pusht_pixels.{md,json,png}`` from the runs and measurements in
    ``--out``; a part missing there is kept from the committed JSON."""
    root, results = Path(args.out), Path(args.results)
    committed = results / "pusht_pixels.json"
    all_runs = pusht_recipe.merge_committed(pusht_recipe.load_runs(root), committed)
    # The levers' short runs have their own table; the curves are the full-schedule runs'.
    runs = [r for r in all_runs if not r["config"]["name"].startswith(LEVER_PREFIX)]
    lever_runs = [r for r in all_runs if r["config"]["name"].startswith(LEVER_PREFIX)]
    measured = {}
    for key in ("profile", "conditions", "speedups"):
        path = root / f"{key}.json"
        measured[key] = (
            json.loads(path.read_text()) if path.exists() else _committed(committed, key)
        )
    write_atomic(committed, json.dumps({"runs": all_runs, **measured}, indent=2) + "\n")
    if runs:
        pusht_recipe._plot(runs, results / "pusht_pixels.png")
    md = results / "pusht_pixels.md"
    notes = ""
    if md.exists() and pusht_recipe.NOTES_MARKER in md.read_text():
        notes = md.read_text().split(pusht_recipe.NOTES_MARKER, 1)[1]
    recipe = PUSHT_PIXEL_CPU_RECIPE
    lines = [
        "# push-T from pixels on a CPU budget",
        "",
        "Written by `python benchmarks/pusht_pixels.py report` from `runs/pusht_pixels` "
        "(`profile`, `speedups`, `conditions`, `straightness`, the runs of "
        "`benchmarks/run_pusht_pixels.sh` and the levers' short runs). "
        f"Recipe (`cot_gym.tasks.PUSHT_PIXEL_CPU_RECIPE`): `CnnUnetPolicy` with "
        f"`policy_kwargs={json.dumps(recipe['policy_kwargs'])}` (the `SmallConvNet` backbone "
        "of `agents/nets/conv.py`: 4x4 patchify stem, 3x3 stride-2 convolutions, GroupNorm, "
        "32-keypoint spatial softmax, on a random 84x84 crop of the 96x96 frame; the agent "
        f"position as a low-dim key), batch {recipe['batch_size']}, lr "
        f"{recipe['learning_rate']:g}, 2 observation frames, chunks of 16 with 2 executed.",
        "",
    ]
    profile_record = measured["profile"]
    if profile_record:
        lines += [
            "## Training step, one thread",
            "",
            f"`python benchmarks/pusht_pixels.py profile`, {profile_record['machine']}, "
            f"{profile_record['date']}{_load(profile_record)}: COT, batch "
            f"{profile_record['batch_size']}, "
            "2 frames per window, a whole `learn` step (batch, coupling, forward, backward, "
            "AdamW, EMA) on synthetic 96x96 demos; median of the timed steps (CPU time of the "
            "process, and wall time on a machine shared with other jobs).",
            "",
            "| backbone | encoder parameters | all parameters | CPU ms / step | fastest step, "
            "CPU ms | wall ms / step |",
            "|---|---|---|---|---|---|",
        ]
        for row in profile_record["rows"]:
            lines.append(
                f"| {row['candidate']} | {row['encoder_parameters']:,} | {row['parameters']:,} "
                f"| {row['cpu_ms_median']:.0f} | {row['cpu_ms_min']:.0f} "
                f"| {row['wall_ms_median']:.0f} |"
            )
        phases = next(
            (r["phases_cpu_ms"] for r in profile_record["rows"] if "phases_cpu_ms" in r), None
        )
        if phases:
            lines += ["", "The recipe's step split (CPU ms, median): "
                      + ", ".join(f"{k} {v:.1f}" for k, v in phases.items()) + "."]  # fmt: skip
        lines.append("")
    if measured["speedups"]:
        lines += speedup_lines(measured["speedups"])
    cond = measured["conditions"]
    if cond:
        mem, pca = cond["memory"], cond["pca"]
        kept = ", ".join(f"{k}: {v:.3f}" for k, v in pca["variance_kept_held_out"].items())
        lines += [
            "## Demos in memory and COT's image conditions",
            "",
            f"`python benchmarks/pusht_pixels.py conditions`, {cond['machine']}, {cond['date']}. "
            f"{mem['demos']} demos = {mem['frames']:,} frames held as uint8: "
            f"{mem['pixels_gib']:.2f} GiB of pixels; peak resident memory "
            f"{mem['peak_rss_gib_after_load']:.2f} GiB after reading them "
            f"({mem['load_s']:.0f} s; the read holds the episodes once more while they are "
            "concatenated). A run keeps one copy.",
            "",
            f"Image PCA: {pca['components_per_frame']} components per frame fitted on "
            f"{pca['fit_frames']:,} frames in {pca['fit_s']:.1f} s (all frames transformed: "
            f"{pca['fit_and_transform_s']:.1f} s), peak traced memory "
            f"{pca['peak_traced_gib']:.2f} GiB; a window's condition features are "
            f"{pca['feature_dim']}-D (2 frames x {pca['components_per_frame']} + 2 x agent "
            f"position). Share of held-out frames' pixel variance kept by the first k "
            f"components: {kept}.",
            "",
            "| coupling | K | batch | mean squared pair distance | vs independent "
            "| batch rows per cluster | condition variance left within clusters "
            "| pairs across clusters | K-means s |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        independent = {r["batch_size"]: r["pair_cost"] for r in cond["couplings"]
                       if r["coupling"] == "independent"}  # fmt: skip
        fmt = lambda v, f: "" if v is None else f.format(v)  # noqa: E731
        for r in cond["couplings"]:
            cross = r.get("cross_cluster_pairs")
            cross = None if cross is None else 100 * cross
            lines.append(
                f"| {r['coupling']} | {r['n_clusters'] or ''} | {r['batch_size']} | "
                f"{r['pair_cost']:.2f} | {r['pair_cost'] / independent[r['batch_size']]:.3f} | "
                f"{fmt(r.get('batch_rows_per_cluster'), '{:.1f}')} | "
                f"{fmt(r.get('within_cluster_variance'), '{:.3f}')} | "
                f"{fmt(cross, '{:.1f} %')} | "
                f"{fmt(r.get('kmeans_s'), '{:.1f}')} |"
            )
        lines.append("")
        if cond.get("levers"):
            lines += lever_pair_lines(cond["levers"], cond.get("encoder_levers"))
    if lever_runs:
        lines += lever_run_lines(lever_runs, (cond or {}).get("levers", []))
    straight = [r for r in all_runs if "straightness" in r]
    if straight:
        lines += straightness_lines(straight)
    if runs:
        lines += [
            "## Learning curves",
            "",
            "Each run: one process, one torch thread, evaluated at the steps listed on 50 "
            f"held-out seeds ({pusht_recipe.EVAL_SEED}-{pusht_recipe.EVAL_SEED + 49}), EMA "
            "weights, fresh seeded noise per chunk; *coverage* = mean of each episode's max "
            "coverage, *success* = share of episodes above 0.95. Training CPU minutes include "
            "the run's one-off demo read and COT's condition fit, not the "
            "evaluations.",
            "",
            "![curves](pusht_pixels.png)",
            "",
            f"### Targets (COT, within {TARGET_CPU_MIN} training CPU minutes)",
            "",
            *target_lines(runs),
            "",
            *[
                f"{r['config']['name']} {r['config']['method']}: trained again to step "
                f"{r['reproduced_to']}, with the same per-episode coverage as the earlier run "
                "at every step evaluated; the points after it are that earlier run's (its "
                "model was not kept)."
                for r in runs
                if "reproduced_to" in r
            ],
            "",
            "| run | method | K | step (planned) | train CPU min | NFE 2 (DP: DDIM 20) "
            "| NFE 1 (DP: DDIM 100) |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in runs:
            c = r["config"]
            for point in r["points"]:
                first, second = pusht_recipe._headline(point)
                lines.append(
                    f"| {c['name']} | {c['method']} | {clusters(c) or ''} | "
                    f"{point['step']} ({c['steps']}) | {point['train_cpu_s'] / 60:.1f} | "
                    f"{first}: {pusht_recipe._cell(point, first)} | "
                    f"{second}: {pusht_recipe._cell(point, second)} |"
                )
        lines += [
            "",
            "## Final table",
            "",
            "Each run's model at the push-T pixel row's steps on the sampler grid, as "
            "`benchmarks/success_vs_nfe.py` graded it after taking the run over (`import-recipe "
            "--tasks pusht-pixels`; the same 50 seeds; `docs/results/success_vs_nfe.md` has "
            "the whole grid), coverage / success; a run not graded there shows its last curve "
            "point.",
            "",
            "| run | method | K | step | "
            + " | ".join(f"flow {k} / DP {d}" for k, d in zip(FINAL_FLOW, FINAL_DP, strict=True))
            + " |",
            "|---|---|---|---|---|---|---|",
        ]
        graded_runs = graded_in_success_vs_nfe(results)
        for r in runs:
            c = r["config"]
            folder = root / c["name"] / f"{c['method']}-s{c['seed']}"
            graded = graded_runs.get(repo_relative(folder))
            scores = graded["scores"] if graded else r["points"][-1]
            step = graded["step"] if graded else r["points"][-1]["step"]
            labels = FINAL_DP if c["method"] == "dp" else FINAL_FLOW
            lines.append(f"| {c['name']} | {c['method']} | {clusters(c) or ''} | {step} | "
                         + " | ".join(_cells(scores, labels)) + " |")  # fmt: skip
    write_atomic(md, "\n".join(lines) + "\n\n" + pusht_recipe.NOTES_MARKER + (notes or "\n"))
    print(md.read_text())


#: ``pusht_recipe.py run`` options of this recipe; options given after them win.
RUN_DEFAULTS = [
    "--obs", OBS, "--policy", "CnnUnetPolicy",
    "--policy-kwargs", json.dumps(recipe_policy_kwargs()),
    "--batch-size", str(PUSHT_PIXEL_CPU_RECIPE["batch_size"]),
    "--lr", str(PUSHT_PIXEL_CPU_RECIPE["learning_rate"]),
    "--n-action-steps", "2", "--episodes", "1000", "--pool", "1000",
    "--steps", "50000", "--eval-every", "2500", "--out", str(RUNS),
]  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["run"]:
        # The recipe's run, with this recipe's defaults before the caller's options.
        pusht_recipe.main(["run", *RUN_DEFAULTS, *argv[1:]])
        return
    if argv[:1] == ["straightness"]:
        pusht_recipe.main(["straightness", "--out", str(RUNS), *argv[1:]])
        return
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("run", help="pusht_recipe.py run with this recipe's defaults")
    sub.add_parser("straightness", help="pusht_recipe.py straightness on these runs")
    p = sub.add_parser("profile", help="a training step of each candidate, one thread")
    p.add_argument("--episodes", type=int, default=4, help="synthetic demos")
    p.add_argument("--episode-length", type=int, default=100)
    p.add_argument("--phase-repeats", type=int, default=20)
    p.add_argument("--only", nargs="*", default=None, help="candidate names to time")
    p.add_argument("--out", default=str(RUNS))
    v = sub.add_parser("speedups", help="A/B of training-step variants, one process")
    v.add_argument("--episodes", type=int, default=4, help="synthetic demos")
    v.add_argument("--episode-length", type=int, default=100)
    v.add_argument("--rounds", type=int, default=4, help="rounds, the variants alternating")
    v.add_argument("--steps", type=int, default=6, help="timed steps per variant and round")
    v.add_argument("--only", nargs="*", default=None, help="variant names to time")
    v.add_argument("--out", default=str(RUNS))
    c = sub.add_parser("conditions", help="COT's image PCA + K-means conditions on the demos")
    c.add_argument("--episodes", type=int, default=1000)
    c.add_argument("--pool", type=int, default=1000)
    c.add_argument("--batches", type=int, default=20, help="training batches per coupling")
    c.add_argument("--held-out", type=int, default=2000, help="frames the variance is read on")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument(
        "--encoder-from",
        default=None,
        metavar="MODEL",
        help="also cluster the conditions from this trained agent's EMA encoder features",
    )
    c.add_argument("--out", default=str(RUNS))
    r = sub.add_parser("report", help="docs/results/pusht_pixels.md from what exists")
    r.add_argument("--out", default=str(RUNS))
    r.add_argument("--results", default=str(RESULTS), help="folder the report is written to")
    args = parser.parse_args(argv)
    commands = {"profile": profile, "speedups": speedups, "conditions": conditions,
                "report": report}  # fmt: skip
    commands[args.command](args)


if __name__ == "__main__":
    main()

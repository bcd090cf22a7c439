"""push-T from pixels on a CPU budget: step time, learning curves and COT's image conditions.

The image twin of ``benchmarks/pusht_recipe.py``: the same runs, evaluation (50 held-out
seeds, mean max coverage and success) and resumable checkpoints, on the
``pixels_agent_pos`` observations (a 96x96 frame and the agent position) with the CPU image
recipe of `cot_gym.tasks.PUSHT_PIXEL_CPU_RECIPE` (small convolutional backbone, "small"
U-Net, batch 64). Subcommands:

- ``profile``: a training step of each candidate backbone on one thread (CPU and wall ms,
  median), and the chosen one's step split into batch, forward, backward and optimiser.
- ``run``: ``pusht_recipe.py run`` with this recipe's defaults (any of its options may be
  given, e.g. ``--method cfm``, ``--resume``, ``--stop-at``); runs go to ``runs/pusht_pixels``.
- ``conditions``: the image PCA and K-means conditions on the demos, with the memory and
  time they take, and how much each coupling shortens the (noise, chunk) pairs.
- ``report``: ``docs/results/pusht_pixels.md`` (+ ``.json``, ``.png``) from what exists.

``benchmarks/run_pusht_pixels.sh`` chains COT, CFM and Diffusion Policy, resuming each.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pusht_recipe
import torch
from _common import describe_machine, write_atomic
from stable_baselines3.common.callbacks import BaseCallback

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
        verbose=0, **extra,
    )  # fmt: skip
    if method == "dp":
        return DiffusionAgent("CnnUnetPolicy", nfe=20, **common)
    return CotAgent("CnnUnetPolicy", coupling=pusht_recipe.METHODS[method], **common)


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
        "batch_size": PUSHT_PIXEL_CPU_RECIPE["batch_size"],
        "n_obs_steps": 2,
        "method": "cot",
        "rows": rows,
    }
    path = Path(args.out) / "profile.json"
    write_atomic(path, json.dumps(record, indent=2) + "\n")
    print(f"wrote {path}")


#: ``pusht_recipe.py run`` options of this recipe; options given after them win.
RUN_DEFAULTS = [
    "--obs", OBS, "--policy", "CnnUnetPolicy",
    "--policy-kwargs", json.dumps(recipe_policy_kwargs()),
    "--batch-size", str(PUSHT_PIXEL_CPU_RECIPE["batch_size"]),
    "--lr", str(PUSHT_PIXEL_CPU_RECIPE["learning_rate"]),
    "--n-action-steps", "2", "--episodes", "1000", "--pool", "1000",
    "--steps", "50000", "--eval-every", "5000", "--out", str(RUNS),
]  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["run"]:
        # The recipe's run, with this recipe's defaults before the caller's options.
        pusht_recipe.main(["run", *RUN_DEFAULTS, *argv[1:]])
        return
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("run", help="pusht_recipe.py run with this recipe's defaults")
    p = sub.add_parser("profile", help="a training step of each candidate, one thread")
    p.add_argument("--episodes", type=int, default=4, help="synthetic demos")
    p.add_argument("--episode-length", type=int, default=100)
    p.add_argument("--phase-repeats", type=int, default=20)
    p.add_argument("--only", nargs="*", default=None, help="candidate names to time")
    p.add_argument("--out", default=str(RUNS))
    args = parser.parse_args(argv)
    {"profile": profile}[args.command](args)


if __name__ == "__main__":
    main()

"""Benchmark the push-T expert and the push-T physics; writes docs/results/pusht_expert.{md,json}.

    OMP_NUM_THREADS=1 python benchmarks/pusht_expert.py [--seeds 100]

Expert: one episode per seed 0 .. seeds-1 (``env.reset(seed=s)``, ``PushTExpert(env,
seed=s)``), 300 steps at most. Success is coverage > 0.95 within the episode; Diffusion
Policy's score (mean over episodes of the max reward) is reported beside it. CPU time is
the process time of the whole episode (planner and env), single-threaded.
Physics: env steps per second of process time, pusher steered into the block so that
most steps have contacts.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pymunk

import cot_gym  # noqa: F401  (registers cot_gym/PushT-v0)
from cot_gym.envs.pusht import GOAL_POSE, PushTEnv
from cot_gym.experts.pusht import PushTExpert

OUT = Path(__file__).resolve().parents[1] / "docs" / "results" / "pusht_expert"


def run_expert(seed: int, rotation: str, temperature: float) -> dict:
    env = gym.make("cot_gym/PushT-v0")
    obs, info = env.reset(seed=seed)
    expert = PushTExpert(env, seed=seed, rotation=rotation, temperature=temperature)
    cpu = time.process_time()
    expert.reset(obs, info)
    start_angle = float(info["block_pose"][2])
    yaw_error = math.remainder(GOAL_POSE[2] - start_angle, 2 * math.pi)
    max_reward, steps, terminated, truncated = 0.0, 0, False, False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        max_reward, steps = max(max_reward, reward), steps + 1
    return {
        "seed": seed,
        "success": bool(info["is_success"]),
        "steps": steps,
        "cpu_s": time.process_time() - cpu,
        "max_reward": max_reward,
        "final_coverage": float(info["coverage"]),
        "start_yaw_error_deg": math.degrees(yaw_error),
        "net_rotation_deg": math.degrees(float(info["block_pose"][2]) - start_angle),
        "rotation_direction": expert.rotation_direction,
    }


def steps_per_second(obs_type: str, n_steps: int) -> float:
    env = PushTEnv(obs_type=obs_type)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    cpu, done = time.process_time(), 0
    while done < n_steps:
        # Aim past the block so the pusher keeps pushing it (contacts are the costly part).
        target = env.block_pose[:2] + rng.normal(0, 30, 2)
        _, _, terminated, _, _ = env.step(target)
        done += 1
        if terminated or done % 300 == 0:
            env.reset(seed=done)
    return n_steps / (time.process_time() - cpu)


def machine() -> dict:
    model = "unknown"
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
    ).stdout.strip()
    return {
        "cpu_model": model,
        "nproc": len(os.sched_getaffinity(0)),
        "threads_used": 1,
        "python": platform.python_version(),
        "pymunk": pymunk.version,
        "git_commit": commit or "unknown",
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100, help="episodes (seeds 0 .. N-1)")
    parser.add_argument("--rotation", default="random", help="PushTExpert rotation")
    parser.add_argument("--temperature", type=float, default=0.3, help="PushTExpert temperature")
    parser.add_argument("--physics-steps", type=int, default=5000, help="steps per speed run")
    parser.add_argument("--out", type=Path, default=OUT, help="output path without suffix")
    args = parser.parse_args()

    episodes = [run_expert(s, args.rotation, args.temperature) for s in range(args.seeds)]
    speed = {m: steps_per_second(m, args.physics_steps) for m in ("state", "keypoints", "pixels")}
    success = np.array([e["success"] for e in episodes])
    steps = np.array([e["steps"] for e in episodes])
    cpu = np.array([e["cpu_s"] for e in episodes])
    net = np.array([e["net_rotation_deg"] for e in episodes])
    large = [e for e in episodes if abs(e["start_yaw_error_deg"]) > 120]
    kept = [e for e in episodes if e["success"]]
    summary = {
        "n_episodes": len(episodes),
        "success_rate": float(success.mean()),
        "dp_score_mean_max_reward": float(np.mean([e["max_reward"] for e in episodes])),
        "steps_median_all": float(np.median(steps)),
        "steps_mean_all": float(steps.mean()),
        "steps_median_success": float(np.median(steps[success])) if success.any() else None,
        "steps_mean_success": float(steps[success].mean()) if success.any() else None,
        "cpu_s_per_demo_mean": float(cpu.mean()),
        "cpu_s_per_demo_median": float(np.median(cpu)),
        "cpu_s_per_demo_max": float(cpu.max()),
        "large_error_starts": len(large),
        "large_error_ccw": sum(e["rotation_direction"] == "ccw" for e in large),
        "large_error_cw": sum(e["rotation_direction"] == "cw" for e in large),
        "net_rotation_positive_kept": sum(e["net_rotation_deg"] > 0 for e in kept),
        "net_rotation_negative_kept": sum(e["net_rotation_deg"] < 0 for e in kept),
        "net_rotation_abs_max_deg": float(np.abs(net).max()),
        "env_steps_per_s": speed,
    }
    settings = {"rotation": args.rotation, "temperature": args.temperature, "max_steps": 300}
    report = {"machine": machine(), "settings": settings, "summary": summary,
              "episodes": episodes}  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(report, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(render(report))
    print(args.out.with_suffix(".md").read_text())


def render(report: dict) -> str:
    m, s, st = report["machine"], report["summary"], report["settings"]
    n = s["n_episodes"]
    lines = [
        "# push-T expert and physics",
        "",
        f"Machine: {m['cpu_model']}, nproc = {m['nproc']}, 1 thread used; Python "
        f"{m['python']}, pymunk {m['pymunk']}; commit {m['git_commit']}, {m['date_utc']} UTC.",
        f"Budget: {n} seeded episodes (seeds 0-{n - 1}), 300 steps each at most; expert "
        f"`PushTExpert(env, seed=s, rotation={st['rotation']!r}, "
        f"temperature={st['temperature']})`. Written by `benchmarks/pusht_expert.py`.",
        "",
        "| metric | value |",
        "|---|---|",
        f"| success rate (coverage > 0.95 within 300 steps) | **{s['success_rate']:.0%}** "
        f"({round(s['success_rate'] * n)}/{n}) |",
        f"| DP score (mean over episodes of max reward) | {s['dp_score_mean_max_reward']:.3f} |",
        f"| episode length, median / mean (all episodes) | {s['steps_median_all']:.0f} / "
        f"{s['steps_mean_all']:.1f} steps |",
        f"| CPU per demo, mean / median / max | {s['cpu_s_per_demo_mean']:.2f} / "
        f"{s['cpu_s_per_demo_median']:.2f} / {s['cpu_s_per_demo_max']:.2f} s |",
        f"| starts > 120 deg from the goal angle: turned ccw / cw | {s['large_error_ccw']} / "
        f"{s['large_error_cw']} (of {s['large_error_starts']}) |",
        f"| successful demos by net block rotation: + (ccw) / - (cw) | "
        f"{s['net_rotation_positive_kept']} / {s['net_rotation_negative_kept']} |",
        f"| largest net rotation in one demo | {s['net_rotation_abs_max_deg']:.0f} deg |",
    ]
    for mode, value in s["env_steps_per_s"].items():
        extra = " (96x96 image rendered every step)" if mode == "pixels" else ""
        lines.append(f"| env steps/s, `{mode}` obs, one core{extra} | {value:,.0f} |")
    lines += [
        "",
        "Success rate and DP score are different numbers: the score credits partial coverage "
        "(reward = clip(coverage / 0.95, 0, 1)), the success rate does not.",
        "ccw means the block angle increases (clockwise on screen, where y points down). "
        "Starts within 120 deg of the goal angle always take the shortest turn, so the "
        "rotation modes split only among the large-error starts; the net-rotation row counts "
        "every kept demo.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()

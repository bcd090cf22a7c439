"""Users' own data, measured: push-T pixel demos as a LeRobot v3.0 folder (AV1 video).

1. Collects ``--episodes`` push-T ``pixels_agent_pos`` expert demos (Minari; reused if there).
2. Writes them as a LeRobot v3.0 folder with AV1 video (`cot_gym.export_dataset`).
3. Reads the same frames back from each, every read in a fresh process (``--repeats``
   times): frames per second decoded into `agents.data.Demonstrations` and the process's
   peak resident memory, beside a process that imports the same modules and reads nothing.
4. Trains a COT agent on the LeRobot folder for ``--steps`` (the CPU image recipe of
   ``cot-gym train``) and evaluates it in ``cot_gym/PushT`` on ``--eval-episodes`` held-out
   seeds; with ``--compare-minari`` also the same run on the Minari demos.

Writes ``docs/results/datasets.md`` and ``.json``.

    python benchmarks/datasets_io.py --episodes 20 --steps 300 --eval-episodes 20

``--large E T C H W`` measures instead camera datasets larger than memory
(`benchmarks/_large_cameras.py`): a synthetic LeRobot folder of ``E`` episodes x ``T``
frames x ``C`` cameras of ``H x W`` trained at 96x96 in memory and from a frame store (peak
memory, step time, the store's one-off cost), added to the report of the last run.

    python benchmarks/datasets_io.py --large 50 500 2 480 640 --large-steps 60

``--lerobot-python PATH`` measures instead the round trip ours -> LeRobot -> ours
(`benchmarks/_lerobot_roundtrip.py`) with LeRobot's own code, run by ``PATH``, a Python with
``lerobot[dataset,diffusion]==0.6.1`` (LeRobot pins its own torch: never install it here):
``--lerobot-episodes`` push-T pixel demos exported as PNG and as AV1, read by
``LeRobotDataset``, written again by LeRobot's writer and read back by our reader; added to the
report of the last run. Without it that section is skipped (the report keeps the last one).

    python3.12 -m venv /tmp/lerobot-venv
    /tmp/lerobot-venv/bin/pip install "lerobot[dataset,diffusion]==0.6.1"
    python benchmarks/datasets_io.py --lerobot-python /tmp/lerobot-venv/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _common import describe_machine, repo_relative, write_atomic, write_json

RUNS = Path("runs/datasets_io")
RESULTS = Path("docs/results")
OBS = "pixels_agent_pos"
#: How the LeRobot folder's features map back onto the env's observation keys.
KEYS = ["observation.image=pixels", "observation.state=agent_pos"]
#: Sections measured by runs of their own (``--large``, ``--lerobot-python``), with their
#: commands: a full run keeps them from the report it replaces.
SEPARATE_SECTIONS = ("large_cameras", "large_command", "lerobot_roundtrip", "lerobot_command")
#: What the report says, and a full run prints, when no LeRobot Python was given.
LEROBOT_SKIPPED = (
    "The LeRobot round trip was not measured: no LeRobot Python was given. Rerun with "
    "`python benchmarks/datasets_io.py --lerobot-python PATH`, PATH a Python with "
    "`lerobot[dataset,diffusion]==0.6.1` (a separate environment: LeRobot pins its own torch)."
)


def read_once(reader: str, path: str) -> dict[str, Any]:
    """One read into `Demonstrations` in this process: seconds, frames, peak RSS (MiB)."""
    import minari  # noqa: F401  (imported by every reader alike, so the baseline has it)

    from agents.data import Demonstrations
    from agents.datasets import open_dataset
    from agents.datasets.optional import require

    require("av"), require("pyarrow.parquet")
    start = time.perf_counter()
    frames = 0
    if reader != "none":
        dataset = open_dataset(path, obs_keys=KEYS) if reader == "lerobot" else path
        demos = Demonstrations.from_dataset(dataset)
        frames = len(demos.observations["pixels"])
    seconds = time.perf_counter() - start
    return {"seconds": seconds, "frames": frames, "peak_rss_mib": peak_rss_mib()}


def peak_rss_mib() -> float:
    """This process's peak resident memory since its exec (``VmHWM``).

    Not ``ru_maxrss``: on Linux that counts the forked copy of the parent before the exec,
    so a child of a large benchmark process reports the parent's size.
    """
    with open("/proc/self/status") as status:
        line = next(line for line in status if line.startswith("VmHWM:"))
    return int(line.split()[1]) / 1024  # kB


def measure_reads(minari_path: Path, lerobot_path: Path, repeats: int) -> dict[str, Any]:
    """Median decode rate and peak memory per reader, each read in a fresh process."""
    out = {}
    for reader, path in [("none", minari_path), ("minari", minari_path),
                         ("lerobot", lerobot_path)]:  # fmt: skip
        runs = []
        for _ in range(repeats):
            line = subprocess.run(
                [sys.executable, __file__, "_read", reader, str(path)],
                check=True, capture_output=True, text=True,
            ).stdout.strip().splitlines()[-1]  # fmt: skip
            runs.append(json.loads(line))
        seconds = float(np.median([r["seconds"] for r in runs]))
        out[reader] = {
            "frames": runs[0]["frames"],
            "seconds_median": seconds,
            "frames_per_s": runs[0]["frames"] / seconds if runs[0]["frames"] else None,
            "peak_rss_mib_median": float(np.median([r["peak_rss_mib"] for r in runs])),
            "runs": runs,
        }
    return out


def frame_error(minari_path: Path, lerobot_path: Path) -> dict[str, float]:
    """How far the AV1 frames are from the exact ones (uint8 levels)."""
    from agents.data import Demonstrations
    from agents.datasets import open_dataset

    exact = Demonstrations.from_dataset(str(minari_path)).observations["pixels"]
    video = Demonstrations.from_dataset(open_dataset(lerobot_path, obs_keys=KEYS))
    error = np.abs(video.observations["pixels"].astype(np.int16) - exact)
    return {"mean_abs": float(error.mean()), "p99_abs": float(np.percentile(error, 99))}


def train_and_eval(dataset: Any, out: Path, args: argparse.Namespace) -> dict[str, Any]:
    from cot_gym.train import TrainSettings, evaluate_agent, train_agent

    settings = TrainSettings(task="pusht", obs_mode=OBS, method="cot", steps=args.steps,
                             seed=args.seed, device="cpu", num_workers=0)  # fmt: skip
    start = time.perf_counter()
    agent = train_agent(settings, dataset, out, checkpoint_every=0, progress=False)
    train_s = time.perf_counter() - start
    result = evaluate_agent(agent, "pusht", OBS, episodes=args.eval_episodes,
                            n_envs=args.eval_envs, vectorization="sync")  # fmt: skip
    keep = ("n_episodes", "success_rate", "mean_max_reward", "score_name", "mean_score", "wall_s")
    return {"train_s": train_s, "eval": {k: getattr(result, k) for k in keep},
            "dataset_info": agent.dataset_info}  # fmt: skip


def folder_mib(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**20


def report(record: dict[str, Any]) -> str:
    reads = record["reads"]
    base = reads["none"]["peak_rss_mib_median"]
    lines = [
        "# Users' own data: push-T pixel demos as a LeRobot v3.0 folder (AV1)",
        "",
        f"Machine: {record['machine']}. Written by `benchmarks/datasets_io.py` "
        f"({record['command']}); {record['date']}."
        + (f" {record['note']}" if record.get("note") else ""),
        "",
        f"Demos: {record['episodes']} push-T `{OBS}` expert episodes, {record['frames']} frames "
        f"of 96x96 RGB, collected with `cot-gym collect`'s code into `{record['minari']}` "
        f"(Minari, exact arrays: {record['minari_mib']:.1f} MiB), written by "
        f"`cot-gym export-dataset` as `{record['lerobot']}` (LeRobot v3.0, {record['encoder']}, "
        f"{record['lerobot_mib']:.1f} MiB) in {record['export_s']:.1f} s. AV1 at LeRobot's "
        f"settings (crf 30, keyframe every 2 frames) is lossy: mean absolute pixel error "
        f"{record['frame_error']['mean_abs']:.2f} levels of 255 (99th percentile "
        f"{record['frame_error']['p99_abs']:.0f}).",
        "",
        "## Reading the frames",
        "",
        f"Each read builds `agents.data.Demonstrations` (every frame as uint8, what training "
        f"holds) in a fresh process; median of {record['repeats']} processes. Peak memory is "
        "the process's peak resident set; the first row imports the same modules and reads "
        "nothing."
        + (f" Measured again by `{record['reads_command']}`." if "reads_command" in record else ""),
        "",
        "| reader | frames | read s | frames / s | peak RSS MiB | over the baseline MiB |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, label in [("none", "baseline (imports only)"), ("minari", "Minari (HDF5)"),
                        ("lerobot", "LeRobot v3.0 (AV1 via PyAV)")]:  # fmt: skip
        r = reads[name]
        rate = f"{r['frames_per_s']:,.0f}" if r["frames_per_s"] else "-"
        lines.append(
            f"| {label} | {r['frames']} | {r['seconds_median']:.2f} | {rate} | "
            f"{r['peak_rss_mib_median']:.0f} | {r['peak_rss_mib_median'] - base:.0f} |"
        )
    lines += [
        "",
        f"The frames themselves are {record['frames'] * 96 * 96 * 3 / 2**20:.1f} MiB as uint8. "
        "The LeRobot reader knows each episode's length from its episode index, so "
        "`Demonstrations` writes the decoded frames into one array allocated once (one episode "
        "decoded at a time besides it); a Minari dataset's episodes are kept until they are "
        "concatenated, when both copies are alive, hence about twice the frames' size. Read "
        "times move with the machine's load between runs; compare rows of one run.",
        "",
        "## Training on the LeRobot folder",
        "",
        f"COT (midpoint, NFE 2), the CPU image recipe of `cot-gym train` "
        f"(`PUSHT_PIXEL_CPU_RECIPE`), {record['steps']} steps, seed {record['seed']}; "
        f"evaluated in `cot_gym/PushT` ({OBS}) on {record['eval_episodes']} held-out seeds "
        "with fresh seeded noise per chunk. A reduced budget: this checks that the AV1 "
        "folder trains an agent that runs in the env, not what the recipe reaches "
        "(docs/results/pusht_recipe.md). One seed each: a difference of a few hundredths "
        "needs more seeds to read.",
        "",
        "| trained on | train s | success rate | mean max coverage |",
        "|---|---:|---:|---:|",
    ]
    for name, run in record["training"].items():
        ev = run["eval"]
        lines.append(
            f"| {name} | {run['train_s']:.0f} | {ev['success_rate']:.2f} | {ev['mean_score']:.3f} |"
        )
    info = record["training"]["LeRobot v3.0 (AV1)"]["dataset_info"]
    lines += ["", f"The agent records what it learned from: `dataset_info` gives fps "
              f"{info['fps']:g} and keys `{info['obs_keys']}`.", ""]  # fmt: skip
    if "large_cameras" in record:
        lines += large_report(record["large_cameras"], record["large_command"])
    if "lerobot_roundtrip" in record:
        lines += roundtrip_report(record["lerobot_roundtrip"], record["lerobot_command"])
    else:
        lines += ["## The LeRobot round trip", "", LEROBOT_SKIPPED, ""]
    return "\n".join(lines)


def large_report(large: dict[str, Any], command: str) -> list[str]:
    """The section of `benchmarks/_large_cameras.py`'s measurements."""
    size, export, runs = large["size"], large["export"], large["runs"]
    frames = size["episodes"] * size["frames"]
    side = large["train_size"]
    memory = runs["in memory"]
    lines = [
        "## Camera datasets larger than memory",
        "",
        f"Measured by `{command}` ({large['date']}; {large['note']}). A synthetic LeRobot "
        f"v3.0 folder written by our exporter (`write_lerobot`, {export['encoder']}, crf 30, "
        f"keyframe every 2 frames): {size['episodes']} episodes x {size['frames']} frames x "
        f"{size['cameras']} cameras of {size['height']}x{size['width']}, "
        f"{frames * size['cameras']:,} frames, {export['raw_gib']:.1f} GiB as uint8 "
        f"({export['mib']:.0f} MiB of AV1), written in {export['seconds'] / 60:.1f} min "
        f"({export['cpu_seconds'] / 60:.1f} CPU min). Each run trains COT with the CPU image "
        f"recipe (`PUSHT_PIXEL_CPU_RECIPE`: small CNN, batch 64) on frames resized to "
        f"{side}x{side} as they are read (`image_size={side}`, Pillow's antialiased "
        f"bilinear), {memory['steps']} steps, torch with 1 thread, in a fresh process. "
        "The first step ends after reading (AV1 decoding and resizing, or the store), COT's "
        "image PCA and K-means. Step time: median of the steps after the first fifth. Peak "
        "memory: the process's peak resident set (`VmHWM`).",
        "",
        "| frames from | to the first step's end s | step s | vs in memory | peak RSS MiB |",
        "|---|---:|---:|---:|---:|",
    ]
    for label, run in runs.items():
        lines.append(
            f"| {label} | {run['to_first_step_s']:.0f} | {run['step_s_median']:.3f} | "
            f"{run['step_s_median'] / memory['step_s_median']:.2f}x | {run['peak_rss_mib']:.0f} |"
        )
    built, reused = runs["frame store, built in this run"], runs["frame store, reused"]
    resized_mib = frames * size["cameras"] * side * side * 3 / 2**20
    pca_mib = min(frames, 4000) * size["cameras"] * side * side * 3 * 4 / 2**20
    lines += [
        "",
        f"The store is {large['store_mib']:.0f} MiB on disk (one `.npy` per camera, "
        f"{side}x{side} uint8). Its one-off cost is the first run's time to its first step's "
        f"end, {built['to_first_step_s']:.0f} s (decoding and resizing every frame, as the "
        f"in-memory run does, and writing the store), against {reused['to_first_step_s']:.0f} s "
        "once it is built (no frame decoded). Without resizing, the frames would need "
        f"{export['raw_gib']:.1f} GiB in memory; resized, the in-memory run holds "
        f"{resized_mib:.0f} MiB of them, the frame store's runs a batch's rows (what the "
        "page cache keeps of the store is the kernel's, not the process's). Every run's "
        "video is resized as each frame is decoded, so no episode is held at 480x640. "
        f"COT's image PCA, fitted on at most 4,000 frames, holds them as float32 "
        f"({pca_mib:.0f} MiB) at the peak of every run. The machine was shared with "
        "other jobs: step times differ by its load as much as by the frames' source.",
        "",
    ]
    return lines


def low_dim_summary(low_dim: dict[str, dict[str, Any]]) -> str:
    """``low_dim`` (key -> `_lerobot_roundtrip.difference`) in words: which keys are exact,
    and the largest error of the others (and whether it is float32 rounding)."""
    exact = [key for key, d in low_dim.items() if d["exact"]]
    words = [f"{len(exact)} of {len(low_dim)} exact"]
    for key, d in low_dim.items():
        if not d["exact"]:
            rounding = " (float32 rounding)" if d["equal_as_float32"] else ""
            words.append(f"`{key}` max {d['max_abs']:.2g}{rounding}")
    return "; ".join(words)


def float32_note(codecs: dict[str, Any]) -> str:
    """A sentence on the float64 features LeRobot's ``ds[i]`` gave as float32, if any."""
    keys = sorted({key for c in codecs.values()
                   for key, d in c["lerobot_reads_ours"]["low_dim"].items()
                   if d["dtypes"] == ["float32", "float64"]})  # fmt: skip
    if not keys:
        return ""
    names = ", ".join(f"`{key}`" for key in keys)
    return (f" {names}: float64 in the demos, in our export and in its `info.json`, LeRobot's "
            "`ds[i]` gives as float32 (its `hf_transform_to_torch` makes each value "
            "`torch.tensor(x)`, and Python floats become torch's default float32); its writer "
            "stores those rounded values in its copy, hence the float32 rounding in both "
            "directions.")  # fmt: skip


def roundtrip_report(trip: dict[str, Any], command: str) -> list[str]:
    """The section of `benchmarks/_lerobot_roundtrip.py`'s measurements."""
    codecs = trip["codecs"]
    height, width, channels = trip["image_shape"]
    files = ", ".join(f"{name.upper()}: {c['files']['data']} data and {c['files']['video']} "
                      "video files" for name, c in codecs.items())  # fmt: skip
    lines = [
        f"## The LeRobot round trip: ours -> LeRobot {trip['lerobot_version']} -> ours",
        "",
        f"Measured by `{command}` ({trip['date']}; {trip['note']}), with LeRobot "
        f"{trip['lerobot_version']}'s own code in a separate Python (`benchmarks/_lerobot_side.py`"
        f", the same script tests/datasets/test_lerobot_interop.py runs). Data: "
        f"{trip['episodes']} push-T `{OBS}` expert episodes (`{trip['minari']}`), "
        f"{trip['frames']} frames of {height}x{width}x{channels} at {trip['fps']} fps, exported "
        "by `cot-gym export-dataset`'s code twice, with PNG frames in the parquet and with AV1 "
        f"video ({trip['encoder']}, crf 30, keyframe every 2 frames), files split at "
        f"{trip['data_files_size_in_mb']} MiB of frames and {trip['video_files_size_in_mb']} "
        f"MiB of video ({files}). LeRobot opens each with `LeRobotDataset(repo_id, root=...)` "
        "(PyAV video backend) and reads every frame `ds[i]`; LeRobot's writer "
        "(`LeRobotDataset.create`, `add_frame`, `save_episode`, `finalize`) writes those frames "
        "as a new dataset, which our reader reads back (`open_dataset` -> `Demonstrations`). "
        "Low-dim arrays: LeRobot's against the columns we wrote (every frame column: action, "
        "state, reward, done, timestamps, indices); ours from LeRobot's copy against the demos "
        "(actions, state) and against our columns. Pixels: mean, 99th percentile and max "
        "absolute error in levels of 255 against the demos' exact frames.",
        "",
        "| export | read by | task | low-dim arrays | pixels mean | p99 | max |",
        "|---|---|---|---|---:|---:|---:|",
    ]
    for name, c in codecs.items():
        for label, side in [("LeRobot (`ds[i]`)", c["lerobot_reads_ours"]),
                            ("ours, LeRobot's copy", c["ours_reads_lerobots_copy"])]:  # fmt: skip
            px = side["pixels"]
            task = "the task string" if side["task_is_string"] else "**not the task string**"
            lines.append(
                f"| {name.upper()} | {label} | {task} | {low_dim_summary(side['low_dim'])} | "
                f"{px['mean_abs']:.2f} | {px['p99_abs']:.0f} | {px['max_abs']:.0f} |"
            )
    lengths = all(c["ours_reads_lerobots_copy"]["episode_lengths_equal"] for c in codecs.values())
    seconds = ", ".join(f"{c['lerobot_seconds']:.0f} s ({name.upper()})"
                        for name, c in codecs.items())  # fmt: skip
    lines += [
        "",
        f'Task: LeRobot\'s `ds[i]["task"]` for every frame, and the tasks our reader finds in '
        f"LeRobot's copy, against our export's task, \"{codecs['png']['tasks'][0]}\". Episode "
        f"lengths of the copy {'equal' if lengths else '**differ from**'} the demos'. "
        "AV1's pixels pass through the encoder once when LeRobot reads our export and twice "
        "in LeRobot's copy (our encode, then LeRobot's after decoding ours). LeRobot's side "
        f"(reading every frame and writing the copy) took {seconds}." + float32_note(codecs),
        "",
    ]
    return lines


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "_read":
        print(json.dumps(read_once(sys.argv[2], sys.argv[3])))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--eval-envs", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--compare-minari", action="store_true")
    parser.add_argument(
        "--large",
        type=int,
        nargs=5,
        metavar=("E", "T", "C", "H", "W"),
        help="measure a synthetic dataset of E episodes x T frames x C cameras of H x W "
        "(frame store against memory) and add it to the report of the last run",
    )
    parser.add_argument("--large-steps", type=int, default=60, help="training steps per run")
    parser.add_argument(
        "--lerobot-python",
        metavar="PATH",
        help="measure the round trip ours -> LeRobot -> ours with LeRobot's code run by this "
        "Python (with lerobot 0.6.1) and add it to the report of the last run",
    )
    parser.add_argument(
        "--lerobot-episodes", type=int, default=20, help="push-T demos in the round trip"
    )
    parser.add_argument(
        "--reads-only",
        action="store_true",
        help="measure the reads again and rewrite the report of the last run (its training kept)",
    )
    args = parser.parse_args()
    if args.large:
        from _large_cameras import measure

        from agents.datasets.video import pick_encoder

        record = json.loads((RESULTS / "datasets.json").read_text())
        names = ("episodes", "frames", "cameras", "height", "width")
        load = os.getloadavg()[0]
        large = measure(RUNS, dict(zip(names, args.large, strict=True)), args.large_steps)
        large["export"]["encoder"] = pick_encoder("av1")
        large["date"] = time.strftime("%Y-%m-%d")
        large["note"] = f"1-minute load average at the start: {load:.1f}"
        large["folder"] = repo_relative(large["folder"])
        record["large_cameras"] = large
        record["large_command"] = "python benchmarks/datasets_io.py " + " ".join(sys.argv[1:])
        write_json(RESULTS / "datasets.json", record)
        write_atomic(RESULTS / "datasets.md", report(record))
        print("\n".join(large_report(large, record["large_command"])))
        return
    if args.lerobot_python:
        from _lerobot_roundtrip import measure as roundtrip

        from agents.datasets.video import pick_encoder

        record = json.loads((RESULTS / "datasets.json").read_text())
        load = os.getloadavg()[0]
        trip = roundtrip(args.lerobot_python, RUNS, args.lerobot_episodes)
        trip.update(encoder=pick_encoder("av1"), date=time.strftime("%Y-%m-%d"),
                    note=f"1-minute load average at the start: {load:.1f}",
                    minari=repo_relative(trip["minari"]))  # fmt: skip
        record["lerobot_roundtrip"] = trip
        record["lerobot_command"] = "python benchmarks/datasets_io.py " + " ".join(sys.argv[1:])
        write_json(RESULTS / "datasets.json", record)
        write_atomic(RESULTS / "datasets.md", report(record))
        print("\n".join(roundtrip_report(trip, record["lerobot_command"])))
        return
    if args.reads_only:
        record = json.loads((RESULTS / "datasets.json").read_text())
        record["reads"] = measure_reads(Path(record["minari"]), Path(record["lerobot"]),
                                        args.repeats)  # fmt: skip
        record["repeats"] = args.repeats
        record["reads_command"] = "python benchmarks/datasets_io.py " + " ".join(sys.argv[1:])
        write_json(RESULTS / "datasets.json", record)
        write_atomic(RESULTS / "datasets.md", report(record))
        print(report(record))
        return

    import torch

    from agents.datasets import open_dataset
    from agents.datasets.video import pick_encoder
    from cot_gym.export_dataset import export_lerobot
    from cot_gym.train import ensure_dataset

    torch.set_num_threads(args.threads)
    minari_path = ensure_dataset("pusht", OBS, f"cot_gym/pusht-{OBS}-io{args.episodes}-v0",
                                 args.episodes, RUNS / "datasets", progress=False)  # fmt: skip
    lerobot_path = RUNS / f"lerobot-{OBS}-{args.episodes}"
    start = time.perf_counter()
    export_lerobot(str(minari_path), lerobot_path, codec="av1", overwrite=True)
    export_s = time.perf_counter() - start
    record: dict[str, Any] = {
        "machine": describe_machine(),
        "command": "python benchmarks/datasets_io.py " + " ".join(sys.argv[1:]),
        "date": time.strftime("%Y-%m-%d"),
        "episodes": args.episodes, "steps": args.steps, "seed": args.seed,
        "eval_episodes": args.eval_episodes, "repeats": args.repeats,
        "minari": repo_relative(minari_path), "lerobot": repo_relative(lerobot_path),
        "minari_mib": folder_mib(minari_path), "lerobot_mib": folder_mib(lerobot_path),
        "encoder": pick_encoder("av1"), "export_s": export_s,
    }  # fmt: skip
    # Other jobs on a shared machine slow every row alike; the load says how busy it was.
    record["note"] = f"1-minute load average at the start: {os.getloadavg()[0]:.1f}."
    earlier = RESULTS / "datasets.json"
    if earlier.is_file():
        kept = json.loads(earlier.read_text())
        record |= {key: kept[key] for key in SEPARATE_SECTIONS if key in kept}
    record["reads"] = measure_reads(minari_path, lerobot_path, args.repeats)
    record["frames"] = record["reads"]["minari"]["frames"]
    record["frame_error"] = frame_error(minari_path, lerobot_path)
    write_json(RESULTS / "datasets.json", record)  # partial results survive a later failure
    record["training"] = {
        "LeRobot v3.0 (AV1)": train_and_eval(
            open_dataset(lerobot_path, obs_keys=KEYS), RUNS / "run-lerobot", args
        )
    }
    if args.compare_minari:
        record["training"]["Minari (exact frames)"] = train_and_eval(
            str(minari_path), RUNS / "run-minari", args
        )
    write_json(RESULTS / "datasets.json", record)
    write_atomic(RESULTS / "datasets.md", report(record))
    print(report(record))
    if "lerobot_roundtrip" not in record:
        print(LEROBOT_SKIPPED)


if __name__ == "__main__":
    main()

"""What the benchmarks share: the benchmark task names, the machine line every table states,
repository-relative paths, atomic writes of reports (text, JSON, PNG) and the hand-written
notes they keep, step timing and peak memory."""

from __future__ import annotations

import io
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from cot_gym.tasks import get_task

REPO = Path(__file__).resolve().parents[1]
#: Benchmark tasks that are a registry task in another observation mode than its first.
OBS_VARIANTS = {"pusht-pixels": ("pusht", "pixels_agent_pos")}


def task_and_mode(task: str) -> tuple[str, str]:
    """The registry task and observation mode a benchmark task trains and evaluates on."""
    name, obs_mode = OBS_VARIANTS.get(task, (task, None))
    return name, obs_mode or get_task(name).default_obs_mode


def describe_machine() -> str:
    """Cores, CPU model, torch version and threads, Python version."""
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as info:
            cpu = next(
                line.split(":", 1)[1].strip() for line in info if line.startswith("model name")
            )
    except OSError:
        pass
    threads = torch.get_num_threads()
    return (
        f"{os.cpu_count()} cores ({cpu}), torch {torch.__version__} with {threads} "
        f"thread{'s' if threads != 1 else ''}, Python {platform.python_version()}"
    )


def repo_relative(path: Path | str) -> str:
    """``path`` as a results file states it: relative to the repository root when inside it
    (a reader's checkout has this layout, not this machine's absolute paths), else absolute."""
    path = Path(path).resolve()
    try:
        return path.relative_to(REPO).as_posix()
    except ValueError:
        return str(path)


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` via a unique temp file renamed into place, so a killed
    write (or a second process writing the same file) never leaves a torn file. The file
    gets the permissions a plain ``open`` would give it (the umask's), not the temp file's."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(
        "w" if isinstance(data, str) else "wb", dir=path.parent, prefix=f".{path.name}.",
        delete=False,
    ) as tmp:  # fmt: skip
        tmp.write(data)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp.name, 0o666 & ~umask)
        os.replace(tmp.name, path)
    except BaseException:
        Path(tmp.name).unlink(missing_ok=True)
        raise


def peak_rss_bytes() -> int:
    """This process's peak resident set size (``VmHWM``).

    Not ``getrusage``'s ``ru_maxrss``: Linux keeps that across ``exec``, so a subprocess
    would report its parent's peak.
    """
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


class StepTimer(BaseCallback):
    """Records the wall-clock time at the end of every training step."""

    def __init__(self) -> None:
        super().__init__()
        self.stamps: list[float] = []

    def _on_step(self) -> bool:
        self.stamps.append(time.perf_counter())
        return True


def step_times(agent, dataset, warmup: int, measure: int) -> list[float]:
    """Wall seconds of ``measure`` consecutive `learn` steps after ``warmup`` steps."""
    timer = StepTimer()
    agent.learn(dataset, warmup + measure + 1, callback=timer, progress_bar=False)
    return np.diff(timer.stamps[warmup:]).tolist()


def kept_notes(path: Path, marker: str) -> str:
    """The text below ``marker`` in an existing report at ``path``: notes written by hand,
    which a rewrite of the report keeps. A newline where there is no report or no marker."""
    if path.exists() and marker in (text := path.read_text()):
        return text.split(marker, 1)[1] or "\n"
    return "\n"


def write_json(path: Path, obj: Any) -> None:
    """`write_atomic` of ``obj`` as indented JSON."""
    write_atomic(path, json.dumps(obj, indent=2) + "\n")


def save_figure(fig: Any, path: Path) -> None:
    """Save a matplotlib figure as a PNG atomically (a temp file, then a rename) and close it."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    write_atomic(path, buffer.getvalue())

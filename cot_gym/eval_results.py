"""What an evaluation returns: per-episode results, their summary and a plain-text table."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["EpisodeResult", "EvalResult", "results_table"]


@dataclass(frozen=True)
class EpisodeResult:
    """One episode. ``length`` counts env steps (not chunks); ``score`` is the max of
    ``info[score_name]`` over the episode (push-T coverage), or None where no step had it."""

    seed: int
    success: bool
    length: int
    total_reward: float
    max_reward: float
    score: float | None


@dataclass(frozen=True)
class EvalResult:
    """Summary of an evaluation; ``episodes`` are in seed order.

    ``success_rate`` is the share of episodes with a successful step; ``mean_max_reward`` the
    mean over episodes of the per-step reward's maximum (Diffusion Policy's push-T score);
    ``mean_score`` the same for ``info[score_name]`` (push-T: ``"coverage"``).
    ``trajectory_variance`` is the trajectory variance (`cot_gym.trajectory_variance`) of the
    executed actions, normalised to [-1, 1] by the action space's bounds. Latencies are
    wall-clock milliseconds per ``predict`` call on a batch of ``predict_batch_size``
    observations, and that call's time divided by the env steps it drove (amortised over the
    batch and the chunk).
    """

    task: str
    n_episodes: int
    success_rate: float
    mean_max_reward: float
    mean_length: float
    trajectory_variance: float | None
    predict_ms_median: float
    predict_ms_p95: float
    predict_ms_per_env_step_median: float
    predict_ms_per_env_step_p95: float
    predict_batch_size: int
    wall_s: float
    score_name: str | None = None
    mean_score: float | None = None
    video_path: str | None = None
    episodes: tuple[EpisodeResult, ...] = field(default_factory=tuple)
    #: Asynchronous runs only (``evaluate(delay=...)``): the delay setting, the joining and
    #: each chunk call's latency (ms) and delay (control steps); None when synchronous.
    realtime: dict[str, Any] | None = None

    def summary(self) -> dict[str, Any]:
        """The headline numbers as ``{label: value}``, in table order."""
        rows: dict[str, Any] = {
            "episodes": self.n_episodes,
            "success rate": self.success_rate,
            "mean max reward": self.mean_max_reward,
        }
        if self.score_name is not None:
            rows[f"mean max {self.score_name}"] = self.mean_score
        rows.update(
            {
                "mean episode length [steps]": self.mean_length,
                "trajectory variance": self.trajectory_variance,
                "predict ms/call median": self.predict_ms_median,
                "predict ms/call p95": self.predict_ms_p95,
                "predict ms/env step median": self.predict_ms_per_env_step_median,
                "predict ms/env step p95": self.predict_ms_per_env_step_p95,
                "predict batch size": self.predict_batch_size,
                "wall time [s]": self.wall_s,
            }
        )
        if self.realtime is not None:
            delays = self.realtime["delays"]
            rows["delay"] = self.realtime["delay"]
            rows["join"] = self.realtime["execution"]["join"]
            rows["delay [steps] median"] = float(np.median(delays)) if delays else None
        return rows

    def table(self) -> str:
        """A plain-text two-column table of :meth:`summary`."""
        return results_table([self], [self.task])

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def save_json(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` as JSON (parents created, atomically: a killed write
        leaves the previous file or none, never half of one); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
        partial.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        os.replace(partial, path)
        return path


def results_table(results: Sequence[EvalResult], labels: Sequence[str]) -> str:
    """Several results side by side (one column each, headed by ``labels``) as plain text."""
    if len(results) != len(labels):
        raise ValueError(f"got {len(results)} results but {len(labels)} labels")
    summaries = [r.summary() for r in results]
    keys = list(dict.fromkeys(k for s in summaries for k in s))

    def fmt(value: Any) -> str:
        if value is None:
            return "-"
        if isinstance(value, float):
            return f"{value:.3f}" if abs(value) < 1e4 else f"{value:.3g}"
        return str(value)

    cells = [[fmt(s.get(k)) for s in summaries] for k in keys]
    width0 = max(len(k) for k in keys)
    widths = [max(len(lab), *(len(row[j]) for row in cells)) for j, lab in enumerate(labels)]
    lines = [
        " | ".join([" " * width0, *(lab.rjust(w) for lab, w in zip(labels, widths, strict=True))]),
        "-+-".join(["-" * width0, *("-" * w for w in widths)]),
    ]
    lines += [
        " | ".join([k.ljust(width0), *(c.rjust(w) for c, w in zip(row, widths, strict=True))])
        for k, row in zip(keys, cells, strict=True)
    ]
    return "\n".join(lines)

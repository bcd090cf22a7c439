"""``cot-gym export-dataset``: one of our Minari datasets as a LeRobot v3.0 folder.

The folder is what ``lerobot``'s ``LeRobotDataset`` writes (`agents.datasets.lerobot_writer`),
so our expert demos open in LeRobot's own tools and train LeRobot's policies, and `learn` /
``cot-gym train --dataset`` read it back.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from cot_gym.cli_options import HelpFormatter

#: ``--codec`` choices: mp4 video codecs, or ``png`` frames inside the parquet (lossless).
CODECS = ("av1", "h264", "png")


def _minari(dataset: str) -> Any:
    import minari

    from cot_gym.train import _as_dataset

    opened = _as_dataset(dataset)  # a folder -> MinariDataset (with a clear error)
    return minari.load_dataset(opened) if isinstance(opened, str) else opened


def _episodes(dataset: Any) -> Iterator[dict[str, Any]]:
    for episode in dataset.iterate_episodes():
        yield {"observations": episode.observations, "actions": episode.actions,
               "rewards": episode.rewards, "terminations": episode.terminations}  # fmt: skip


def _description(dataset: Any) -> str:
    """The dataset's description (Minari metadata), else its id."""
    metadata = dataset.storage.metadata
    return str(metadata.get("description") or metadata.get("dataset_id") or dataset.id)


def _env_fps(dataset: Any) -> int | None:
    """The control rate of the env that recorded ``dataset`` (its ``render_fps``), if known."""
    try:
        env = dataset.recover_environment()
    except Exception:  # any env that cannot be rebuilt here (e.g. a missing suite): ask for --fps
        return None
    try:
        fps = env.metadata.get("render_fps")
    finally:
        env.close()
    return int(fps) if fps else None


def export_lerobot(
    dataset: str,
    out: str | Path,
    fps: int | None = None,
    codec: str = "av1",
    task: str | None = None,
    overwrite: bool = False,
    data_files_size_in_mb: float | None = None,
    video_files_size_in_mb: float | None = None,
) -> Path:
    """Write the Minari dataset ``dataset`` (an id or folder) as a LeRobot v3.0 folder ``out``.

    Args:
        dataset: A Minari dataset id or folder.
        out: The folder to write (it appears only when complete).
        fps: Frames per second (default: the recording env's ``render_fps``).
        codec: Image keys as ``"av1"`` (LeRobot's default) or ``"h264"`` mp4, or ``"png"``.
        task: The task text of every episode (default: the dataset's description).
        overwrite: Replace ``out`` if it exists.
        data_files_size_in_mb: Size (MiB) at which a frame parquet file is full (the next
            episodes go to the next file); None: LeRobot's default, 100.
        video_files_size_in_mb: The same for each camera's mp4 files; None: 200.

    Raises:
        ValueError: If no fps is known, PyAV has no encoder for ``codec``, or a size is not
            positive.
    """
    from agents.datasets.lerobot_writer import write_lerobot
    from agents.datasets.video import pick_encoder

    if codec not in CODECS:
        raise ValueError(f"codec must be one of {CODECS}, got {codec!r}")
    if codec != "png":
        pick_encoder(codec)  # fail now, naming the encoders tried, before reading anything
    sizes = {"data_files_size_in_mb": data_files_size_in_mb,
             "video_files_size_in_mb": video_files_size_in_mb}  # fmt: skip
    data = _minari(dataset)
    fps = fps or _env_fps(data)
    if fps is None:
        raise ValueError(f"{dataset}: its env's frame rate is unknown; pass --fps")
    return write_lerobot(
        _episodes(data),
        out,
        fps,
        task=task if task is not None else _description(data),
        video_codec=None if codec == "png" else codec,
        overwrite=overwrite,
        **{k: v for k, v in sizes.items() if v is not None},
    )


def add_export_dataset_command(subparsers: argparse._SubParsersAction) -> None:
    """Register ``cot-gym export-dataset``."""
    parser = subparsers.add_parser(
        "export-dataset",
        help="write a Minari dataset as a LeRobot v3.0 folder (AV1 video, parquet frames)",
        description=(
            "Write a Minari dataset (e.g. one `cot-gym collect` made) as a LeRobot v3.0 "
            "dataset folder that LeRobot's LeRobotDataset opens: meta/info.json, meta/episodes, "
            "meta/tasks.parquet, meta/stats.json, data/chunk-XXX/file-YYY.parquet and, per image "
            "key, videos/<key>/chunk-XXX/file-YYY.mp4 (a new file once one reaches its size). "
            "One image key becomes observation.image, one low-dim key observation.state "
            "(several: observation.<key>)."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--dataset", required=True, help="Minari dataset id or folder")
    parser.add_argument("--out", required=True, help="LeRobot folder to write")
    parser.add_argument(
        "--fps", type=int, default=None, help="frames per second (default: the env's render_fps)"
    )
    parser.add_argument(
        "--codec",
        choices=CODECS,
        default="av1",
        help="image keys as AV1 (LeRobot's default) or H.264 mp4, or lossless PNG in the parquet",
    )
    parser.add_argument(
        "--task-text", default=None, help="episodes' task text (default: the description)"
    )
    parser.add_argument(
        "--data-files-size-in-mb",
        type=float,
        default=None,
        help="size (MiB) at which a frame parquet file is full (LeRobot's default: 100)",
    )
    parser.add_argument(
        "--video-files-size-in-mb",
        type=float,
        default=None,
        help="size (MiB) at which a camera's mp4 file is full (LeRobot's default: 200)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    parser.set_defaults(func=_export_dataset)


def _export_dataset(args: argparse.Namespace) -> int:
    out = export_lerobot(args.dataset, args.out, args.fps, args.codec, args.task_text,
                         args.overwrite, args.data_files_size_in_mb,
                         args.video_files_size_in_mb)  # fmt: skip
    print(f"wrote {out} (LeRobot v3.0, {args.codec})")
    return 0
